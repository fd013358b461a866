"""The scripted-expert interface: privileged-state controllers that drive LIBERO's OSC_POSE arm."""

from __future__ import annotations

import abc
from typing import Any

import numpy as np


class ScriptedExpert(abc.ABC):
    """A privileged-state controller for one LIBERO task.

    ``reset(env)`` is called after the env is reset to an initial state (and settled); ``act(obs)`` is
    called once per step with LIBERO's observation dict and returns a 7-D OSC_POSE action
    (dx, dy, dz, droll, dpitch, dyaw in [-1, 1], gripper: -1 open, +1 close). ``env`` is LIBERO's
    ``OffScreenRenderEnv`` (``env.env`` is the robosuite env; re-fetch ``env.env.sim`` after each reset).
    """

    def __init__(self, task_name: str):
        self.task_name = task_name
        self.env: Any = None

    def reset(self, env: Any) -> None:
        """Start a new episode in ``env`` (already reset to its initial state)."""
        self.env = env

    @abc.abstractmethod
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The next action, shape (7,), float64."""

    @property
    def finished(self) -> bool:
        """True once the expert has run through its whole plan (it may then idle)."""
        return False
