"""Stand-ins for the acting-agent tests: a counting robot env, a stub planner, a tiny policy."""

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from flip_rl.agents.agent import QUERY_POINTS, ActingAgent
from flip_rl.config import PolicyConfig
from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims

DIMS = PolicyDims(
    history=2, views=2, image_size=16, proprio_dim=5, embedding_dim=8, plan_horizon=3, num_points=4
)


class CountingEnv(EnvBase):
    """A stand-in robot env: the frame's pixels encode the step count; episodes last ``length`` steps."""

    def __init__(self, length: int = 100, success_at: int | None = None):
        super().__init__(batch_size=[])
        self.length = length
        self.success_at = success_at  # the episode succeeds (and ends) at this step
        d = DIMS
        self.observation_spec = Composite(
            obs=Composite(
                pixels=Unbounded(shape=(d.views, 3, d.image_size, d.image_size), dtype=torch.uint8),
                proprio=Unbounded(shape=(d.proprio_dim,)),
            ),
            language_instruction=NonTensor(shape=(), example_data="do the task"),
            success=Unbounded(shape=(1,), dtype=torch.bool),
        )
        self.action_spec = Bounded(-1, 1, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _obs(self) -> TensorDict:
        d = DIMS
        pix = torch.full((d.views, 3, d.image_size, d.image_size), self.t % 256, dtype=torch.uint8)
        out = TensorDict({"obs": {"pixels": pix, "proprio": torch.full((d.proprio_dim,), float(self.t))}}, [])
        out.set_non_tensor("language_instruction", "do the task")
        out["success"] = torch.tensor([self.success_at is not None and self.t >= self.success_at])
        return out

    def _reset(self, td=None, **kwargs):
        self.t = 0
        out = self._obs()
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, td):
        self.t += 1
        out = self._obs()
        done = torch.tensor([self.t >= self.length]) | out["success"]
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


def noisy_dp_agent():
    """The tiny ``dp`` agent with random weights everywhere (a fresh one's zero-initialised output layer
    gives zero actions whatever the noise): its DDIM actions depend on the noise."""
    agent, _ = _agent("dp")
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in agent.policy.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    return agent
