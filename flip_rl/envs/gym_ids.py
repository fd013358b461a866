"""The gymnasium ids of the LIBERO tasks (``flip_rl/LIBERO-10-0`` …) and their registration.

Cheap to import (gymnasium only): ``import flip_rl.envs`` registers the ids; the env class
(:class:`~flip_rl.envs.gym_registration.LiberoGymEnv`, which loads TorchRL and LIBERO) is imported by
``gym.make`` through the entry point.
"""

from __future__ import annotations

import gymnasium as gym

SUITE_IDS = {
    "libero_10": ("LIBERO-10", 10),
    "libero_90": ("LIBERO-90", 90),
    "libero_spatial": ("LIBERO-Spatial", 10),
    "libero_object": ("LIBERO-Object", 10),
    "libero_goal": ("LIBERO-Goal", 10),
}


def gym_id(suite: str, task_id: int) -> str:
    """The gymnasium id of a task, e.g. ``flip_rl/LIBERO-10-0``."""
    return f"flip_rl/{SUITE_IDS[suite][0]}-{int(task_id)}"


def register_gym_envs() -> None:
    """Register every LIBERO task id with gymnasium (cheap: no LIBERO import until ``gym.make``)."""
    for suite, (prefix, n) in SUITE_IDS.items():
        for i in range(n):
            env_id = f"flip_rl/{prefix}-{i}"
            if env_id in gym.registry:
                continue
            gym.register(
                id=env_id,
                entry_point="flip_rl.envs.gym_registration:LiberoGymEnv",
                kwargs={"suite": suite, "task_id": i},
                max_episode_steps=None,
                disable_env_checker=True,
            )
