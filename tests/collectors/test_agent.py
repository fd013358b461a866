import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from flip_rl.collectors.agent import QUERY_POINTS, ActingAgent
from flip_rl.config import PolicyConfig
from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING, PIXELS, PROPRIO
from flip_rl.errors import InputError
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims

torch.set_num_threads(1)
DIMS = PolicyDims(
    history=2, views=2, image_size=16, proprio_dim=5, embedding_dim=8, plan_horizon=3, num_points=4
)


class CountingEnv(EnvBase):
    """A stand-in robot env: the frame's pixels encode the step count; episodes last ``length`` steps."""

    def __init__(self, length: int = 100):
        super().__init__(batch_size=[])
        self.length = length
        d = DIMS
        self.observation_spec = Composite(
            obs=Composite(
                pixels=Unbounded(shape=(d.views, 3, d.image_size, d.image_size), dtype=torch.uint8),
                proprio=Unbounded(shape=(d.proprio_dim,)),
            ),
            language_instruction=NonTensor(shape=(), example_data="do the task"),
        )
        self.action_spec = Bounded(-1, 1, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _obs(self) -> TensorDict:
        d = DIMS
        pix = torch.full((d.views, 3, d.image_size, d.image_size), self.t % 256, dtype=torch.uint8)
        out = TensorDict({"obs": {"pixels": pix, "proprio": torch.full((d.proprio_dim,), float(self.t))}}, [])
        out.set_non_tensor("language_instruction", "do the task")
        return out

    def _reset(self, td=None, **kwargs):
        self.t = 0
        out = self._obs()
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, td):
        self.t += 1
        out = self._obs()
        done = torch.tensor([self.t >= self.length])
        out.update({"reward": torch.zeros(1), "done": done, "terminated": done})
        return out

    def _set_seed(self, seed):
        return seed


class StubPlanner(TensorDictModuleBase):
    """Writes a constant plan and records what it was asked to plan from."""

    in_keys = [HISTORY_PIXELS, QUERY_POINTS, LANGUAGE_EMBEDDING]
    out_keys = [("plan", "flow"), ("plan", "video")]

    def __init__(self):
        super().__init__()
        self.calls = 0
        self.seen_frames: list[torch.Tensor] = []

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        d = DIMS
        n = td.shape[0]
        self.calls += 1
        self.seen_frames.append(td[HISTORY_PIXELS][:, :, 0, 0, 0, 0].clone())
        assert td[QUERY_POINTS].shape == (n, d.views, d.num_points, 2)
        td["plan", "flow"] = td[QUERY_POINTS][:, :, None].expand(n, d.views, d.plan_horizon, d.num_points, 2)
        td["plan", "video"] = td[HISTORY_PIXELS][:, -1:].expand(
            n, d.plan_horizon, *td[HISTORY_PIXELS].shape[2:]
        )
        return td


def _policy(variant="fv"):
    cfg = PolicyConfig(
        variant=variant, hidden=16, depth=1, heads=2, inference_steps=2, image_patch=8, image_tokens=1
    )
    return PlanConditionedDiffusionPolicy(cfg, DIMS)


def _agent(variant="fv", planner=None, **kw):
    planner = StubPlanner() if planner is None else planner
    agent = ActingAgent(_policy(variant), planner, n_action_steps=8, language_embedding=torch.ones(8), **kw)
    return agent, planner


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
