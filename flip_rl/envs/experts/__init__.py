"""Scripted experts for LIBERO tasks (privileged state + OSC_POSE).

expert = make_expert("libero_10", 0)
expert.reset(env)           # env: LIBERO OffScreenRenderEnv/ControlEnv, reset + init state + settled
action = expert.act(obs)    # (7,) OSC_POSE delta action
"""

from __future__ import annotations

from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.experts.libero_10 import libero_10_expert
from flip_rl.envs.experts.rollout import libero_task
from flip_rl.errors import InputError

SUPPORTED_SUITES = ("libero_10",)
N_TASKS = {"libero_10": 10}


def make_expert(suite: str, task_id: int) -> ScriptedExpert:
    """The scripted expert for task ``task_id`` of LIBERO suite ``suite``.

    Raises :class:`InputError` for a suite without experts or a task id out of range.
    """
    if suite not in SUPPORTED_SUITES:
        raise InputError(f"suite {suite!r} has no scripted experts; expected one of {list(SUPPORTED_SUITES)}")
    if isinstance(task_id, bool) or not isinstance(task_id, int) or not 0 <= task_id < N_TASKS[suite]:
        raise InputError(f"task_id {task_id!r} for {suite!r}: expected an int in 0..{N_TASKS[suite] - 1}")
    return libero_10_expert(task_id, libero_task(suite, task_id).name)


__all__ = ["ScriptedExpert", "make_expert"]
