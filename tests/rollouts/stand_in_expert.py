"""A scripted expert for collection tests: moves the arm down a little, finished after ``steps_to_finish`` steps."""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.base import ScriptedExpert


class DescendingExpert(ScriptedExpert):
    """Commands a small downward motion with the gripper open; ``finished`` after ``steps_to_finish`` steps."""

    steps_to_finish = 6

    def __init__(self, task_name: str, steps_to_finish: int | None = None):
        super().__init__(task_name)
        if steps_to_finish is not None:
            self.steps_to_finish = steps_to_finish
        self.steps = 0

    def reset(self, env):
        super().reset(env)
        self.steps = 0

    def act(self, obs):
        self.steps += 1
        return np.array([0.0, 0.0, -0.3, 0.0, 0.0, 0.0, -1.0])

    @property
    def finished(self) -> bool:
        return self.steps >= self.steps_to_finish
