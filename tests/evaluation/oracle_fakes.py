"""Stand-ins for the oracle-comparison tests: an oracle planner whose plans are a known offset from the stub
world-model planner's, experts that can (or cannot) restart mid-episode, an env logging its actions."""

from __future__ import annotations

import torch
from agents.agent_fakes import DIMS
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flip_rl.data.schema import ACTION, FLOW_VISIBLE, PLAN_FLOW, PLAN_VIDEO, QUERY_POINTS
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.experts.plan_expert import PlanExpert

from .ladder_fakes import InitStateEnv

# The stub planner (agents.agent_fakes.StubPlanner) plans the query points standing still and the current
# frame (every pixel = the step count t). FakeOracle's plan differs by a known amount:
SHIFT_MOVING = (3.0, 4.0)  # even points, from step 1 on: 5 px off, and a 5 px step (moving) at step 1
SHIFT_STILL = (0.3, 0.4)  # odd points, from step 1 on: 0.5 px off, a 0.5 px step (not moving)
FRAME_OFFSET = 51  # its frames are t + 51: an error of 0.2 on [0, 1] pixels everywhere
ADE_PX = (5.0 + 0.5) / 2  # every (point, step) pair at steps 1, 2: half 5 px, half 0.5 px
ADE_MOVING_PX = 5.0  # the moving pairs: the even points at step 1
PSNR_DB = 13.979400086720377  # 10 log10(1 / 0.2²)


class Replayable(PlanExpert):
    """A PlanExpert (restartable by replay) with an empty plan."""

    def plan(self):
        yield from ()


class Opaque(ScriptedExpert):
    """A scripted expert that is no PlanExpert (the oracle cannot restart it)."""

    def act(self, obs):
        return torch.zeros(7).numpy()


class FakeOracle(TensorDictModuleBase):
    """Stands in for :class:`~flip_rl.planners.oracle.OraclePlanner` on a counting env: ``attach(env)`` /
    ``observe`` record the env's step count t at each reset and step (through its OracleRecorder); a plan
    is the query points moved by ``SHIFT_MOVING`` / ``SHIFT_STILL`` (even / odd points) from step 1 on, and
    frames of value t + ``FRAME_OFFSET``. ``expert_factory`` as the real one's (checked before episodes)."""

    def __init__(self, expert_factory=None):
        super().__init__()
        self.in_keys = [QUERY_POINTS]
        self.out_keys = [PLAN_FLOW, PLAN_VIDEO, FLOW_VISIBLE]
        self.expert_factory = expert_factory or (lambda suite, task_id: Replayable("fake"))
        self.env, self.seen, self.calls, self.closed = None, [], 0, False

    def attach(self, env):
        self.env, self.seen = env, []

    def observe(self, new_episode: bool) -> None:
        if new_episode:
            self.seen = []
        self.seen.append(int(self.env.t))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        query = td.get(QUERY_POINTS)[0]  # V×K×2
        views, k = query.shape[:2]
        length, size = DIMS.plan_horizon, DIMS.image_size
        shift = torch.zeros(k, 2)
        shift[0::2], shift[1::2] = torch.tensor(SHIFT_MOVING), torch.tensor(SHIFT_STILL)
        flow = query[:, None].repeat(1, length, 1, 1)
        flow[:, 1:] += shift
        video = torch.full((length, views, 3, size, size), self.seen[-1] + FRAME_OFFSET, dtype=torch.uint8)
        td.set(PLAN_FLOW, flow[None])
        td.set(PLAN_VIDEO, video[None])
        td.set(FLOW_VISIBLE, torch.ones(1, views, length, k, dtype=torch.bool))
        self.calls += 1
        return td

    def close(self):
        self.closed = True


class ActionLogEnv(InitStateEnv):
    """An :class:`InitStateEnv` appending every action it executes to ``actions``."""

    def __init__(self, task_id, init_ids, started, actions):
        super().__init__(task_id, init_ids, started)
        self.executed = actions

    def _step(self, td):
        self.executed.append(td.get(ACTION).clone())
        return super()._step(td)
