import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.agents.agent import ActingAgent
from flip_rl.data.schema import PIXELS, PROPRIO
from flip_rl.errors import InputError

from .agent_fakes import CountingEnv, _agent, _policy, noisy_dp_agent

torch.set_num_threads(1)


def test_collector_replans_every_n_action_steps():
    agent, planner = _agent()
    env = TransformedEnv(CountingEnv(length=100), InitTracker())
    collector = Collector(env, agent, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["action"].shape == (24, 7)
    assert planner.calls == 3  # steps 0, 8, 16
    assert agent.plan_steps == [0, 8, 16]  # no dry-run call by the collector (the agent has a spec)
    replanned = batch["agent", "replanned"].reshape(-1)
    assert replanned.nonzero().reshape(-1).tolist() == [0, 8, 16]
    # the planner saw the last h frames: at step 8 frames 7 and 8
    assert planner.seen_frames[1].tolist() == [[7, 8]]
    # the executed actions are the first 8 of each chunk, in order
    torch.testing.assert_close(batch["action"][16:24], agent.last_plan["action"][0, :8])


def test_episode_start_replans_and_pads_history_with_the_first_frame():
    agent, planner = _agent()
    env = TransformedEnv(CountingEnv(length=5), InitTracker())  # episodes of 5 steps
    collector = Collector(env, agent, frames_per_batch=12, total_frames=12)
    next(iter(collector))
    collector.shutdown()
    # episode starts at calls 0, 5, 10 force a new plan even though the queue had actions left
    assert agent.plan_steps == [0, 5, 10]
    assert planner.seen_frames[1].tolist() == [[0, 0]]  # a fresh episode: history padded with frame 0


def test_dp_variant_runs_without_a_planner():
    policy = _policy("dp")
    agent = ActingAgent(policy, None, n_action_steps=4, language_embedding=torch.ones(8))
    env = TransformedEnv(CountingEnv(), InitTracker())
    td = env.reset()
    for _ in range(9):
        td = env.step(agent(td))["next"]
    assert agent.plan_steps == [0, 4, 8] and agent.planning_seconds == 0.0


def test_batched_rows_keep_their_own_queues():
    agent, planner = _agent()
    td = CountingEnv()._reset()
    rows = torch.stack([td, td], 0)
    rows["is_init"] = torch.ones(2, 1, dtype=torch.bool)
    out = agent(rows.clone())
    assert out["action"].shape == (2, 7)
    rows["is_init"] = torch.tensor([[False], [True]])
    agent(rows.clone())  # only row 1 restarts: one plan call for that row alone
    assert planner.calls == 2 and agent._left.tolist() == [6, 7]


def test_agent_errors():
    with pytest.raises(InputError, match="needs a planner"):
        ActingAgent(_policy("f"), None, language_embedding=torch.ones(8))
    with pytest.raises(InputError, match="n_action_steps"):
        ActingAgent(_policy("dp"), None, n_action_steps=17, language_embedding=torch.ones(8))
    agent, _ = _agent()
    td = CountingEnv()._reset()
    td[PIXELS] = td[PIXELS][:1]
    with pytest.raises(InputError, match="trained on"):
        agent(td)
    td = CountingEnv()._reset().exclude(PROPRIO)
    with pytest.raises(InputError, match="proprio"):
        agent(td)


def _rows(n: int, t: int) -> TensorDict:
    """n rows of CountingEnv's observation at step t (episode start at t = 0)."""
    td = torch.stack([CountingEnv()._obs() for _ in range(n)])
    td[PIXELS] = td[PIXELS] + t
    td["is_init"] = torch.full((n, 1), t == 0)
    return td


def test_a_seeded_row_acts_as_alone_after_manual_seed():
    agent = noisy_dp_agent()
    agent.seed_row(0, 5)
    agent.seed_row(1, 7)
    both = [agent(_rows(2, t))["action"].clone() for t in range(10)]  # two chunks of 8
    for row, seed in ((0, 5), (1, 7)):
        alone = noisy_dp_agent()
        torch.manual_seed(seed)
        actions = [alone(_rows(1, t))["action"][0] for t in range(10)]
        torch.testing.assert_close(torch.stack([a[row] for a in both]), torch.stack(actions))
    assert not torch.equal(both[0][0], both[0][1])
    assert agent.row_seconds(0)[1] > 0 and agent.plan_calls == 4  # one call per row and chunk


def test_rows_left_out_of_a_partial_step_keep_their_queue():
    agent = noisy_dp_agent()
    first = agent(_rows(2, 0))["action"].clone()
    td = _rows(2, 1)
    td["_step"] = torch.tensor([True, False])
    paused = agent(td)
    assert torch.equal(paused["action"][1], torch.zeros(7)) and agent._left.tolist() == [6, 7]
    assert not paused["agent", "replanned"].any()
    resumed = agent(_rows(2, 1))["action"]
    torch.testing.assert_close(resumed[1], agent._queue[1, 1])
    assert not torch.equal(resumed[1], first[1])
