"""An expert whose policy is a plan: a generator of actions built from skills at ``reset``."""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.experts.motion import Actions, Motion
from flip_rl.envs.experts.scene import Scene


class PlanExpert(ScriptedExpert):
    """``plan()`` yields one action per step; once it is exhausted the expert idles (``finished``)."""

    def __init__(self, task_name: str):
        super().__init__(task_name)
        self.scene: Scene | None = None
        self.motion: Motion | None = None
        self._plan: Actions | None = None
        self._finished = False

    def reset(self, env: Any) -> None:
        super().reset(env)
        self.scene = Scene(env)
        self.motion = Motion(self.scene)
        self._finished = False
        self._plan = self.plan()

    @abc.abstractmethod
    def plan(self) -> Actions:
        """The whole episode's actions (reads ``self.scene`` live, drives ``self.motion``)."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._plan is None or self.motion is None:
            raise RuntimeError("call reset(env) before act(obs)")
        if not self._finished:
            try:
                return np.asarray(next(self._plan), dtype=np.float64)
            except StopIteration:
                self._finished = True
        return self.motion.idle()

    @property
    def finished(self) -> bool:
        return self._finished
