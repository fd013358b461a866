import pytest
import torch
from agent_fakes import CountingEnv, _agent, _policy
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.collectors.agent import ActingAgent
from flip_rl.data.schema import PIXELS, PROPRIO
from flip_rl.errors import InputError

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
