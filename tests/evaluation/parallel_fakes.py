"""A picklable stand-in env for the parallel closed-loop tests: episodes whose end depends on the actions."""

from __future__ import annotations

from pathlib import Path

import torch
from agents.agent_fakes import DIMS
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, InitTracker

from flip_rl.data.schema import PIXELS_RENDERED, RENDER
from flip_rl.evaluation.closed_loop import AgentEnv


class ActionSumEnv(EnvBase):
    """Starts its episodes at ``init_ids`` in turn (or as ``set_init_state_sequence`` says); an episode
    succeeds at the first step t >= 3 where ``int(1e4·|Σ actions|) % 4 == init % 4`` and is cut at 12 steps.
    Each episode's first step appends ``task,init`` to ``log`` (a file shared by the worker processes).
    ``on_request``: render (fill the pixels) only at the steps whose input's ``"render"`` asks, as
    ``FlipLiberoEnv(render="on_request")`` does; the others' pixels are zeros."""

    def __init__(self, task_id: int, init_ids: list[int], log: Path, on_request: bool = False):
        super().__init__(batch_size=[])
        self.on_request = on_request
        d = DIMS
        self.observation_spec = Composite(
            obs=Composite(
                pixels=Unbounded(shape=(d.views, 3, d.image_size, d.image_size), dtype=torch.uint8),
                proprio=Unbounded(shape=(d.proprio_dim,)),
            ),
            language_instruction=NonTensor(shape=(), example_data="do the task"),
            success=Unbounded(shape=(1,), dtype=torch.bool),
            group_id=Unbounded(shape=(1,), dtype=torch.int64),
        )
        if on_request:
            self.observation_spec["obs", "rendered"] = Unbounded(shape=(1,), dtype=torch.bool)
            self.state_spec = Composite({RENDER: Unbounded(shape=(1,), dtype=torch.bool)})
        self.action_spec = Bounded(-1, 1, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self.task_id, self.log = task_id, Path(log)
        self.set_init_state_sequence(init_ids)
        self.t, self.init, self.total = 0, -1, 0.0

    def set_init_state_sequence(self, indices: list[int]) -> None:
        self.sequence, self.episode = [int(i) for i in indices], 0

    def _obs(self, success: bool, render: bool = True) -> TensorDict:
        d = DIMS
        value = (self.t * 7 + int(1e3 * abs(self.total))) % 256 if render else 0
        pix = torch.full((d.views, 3, d.image_size, d.image_size), value, dtype=torch.uint8)
        prop = torch.full((d.proprio_dim,), self.total)
        out = TensorDict({"obs": {"pixels": pix, "proprio": prop}}, [])
        out.set_non_tensor("language_instruction", "do the task")
        out["success"] = torch.tensor([success])
        out["group_id"] = torch.tensor([self.init])
        if self.on_request:
            out[PIXELS_RENDERED] = torch.tensor([render])
        return out

    def _reset(self, td=None, **kwargs):
        self.init = self.sequence[self.episode % len(self.sequence)]
        self.episode += 1
        self.t, self.total = 0, 0.0
        out = self._obs(False)
        out.update(self.full_done_spec.zero())
        if self.on_request:
            out[RENDER] = torch.ones(1, dtype=torch.bool)
        return out

    def _step(self, td):
        if self.t == 0:
            with open(self.log, "a") as f:
                f.write(f"{self.task_id},{self.init}\n")
        self.t += 1
        self.total += float(td["action"].sum())
        success = self.t >= 3 and int(1e4 * abs(self.total)) % 4 == self.init % 4
        request = td.get(RENDER, None) if self.on_request else None
        out = self._obs(success, render=request is None or bool(request.reshape(-1)[0]))
        done = torch.tensor([success or self.t >= 12])
        out.update({"reward": torch.zeros(1), "done": done, "terminated": done})
        return out

    def _set_seed(self, seed):
        return seed


class ActionSumEnvFactory:
    """``make_env(task_id, init_ids)`` of :func:`evaluate_closed_loop` (picklable: worker processes build it)."""

    def __init__(self, log: Path, on_request: bool = False):
        self.log, self.on_request = Path(log), on_request

    def __call__(self, task_id: int, init_ids: list[int]) -> AgentEnv:
        return AgentEnv(ActionSumEnv(task_id, init_ids, self.log, self.on_request), InitTracker())


def started(log: Path) -> list[tuple[int, int]]:
    """The (task, init state) episodes begun so far, in the order their first steps ran."""
    if not Path(log).exists():
        return []
    return [tuple(int(x) for x in line.split(",")) for line in Path(log).read_text().split()]
