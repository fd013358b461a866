"""LIBERO tasks as gymnasium environments, for users outside TorchRL.

    import gymnasium as gym
    import flip_rl.envs  # registers the ids
    env = gym.make("flip_rl/LIBERO-10-0", image_size=64, views=("agentview", "robot0_eye_in_hand"))
    obs, info = env.reset(options={"init_state_id": 3})
    obs["pixels"]      # V×3×H×W uint8 upright;  obs["proprio"] 15 float32;  obs["sim_state"] float64
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Ids: ``flip_rl/LIBERO-10-<i>``, ``LIBERO-90-<i>``, ``LIBERO-Spatial-<i>``, ``LIBERO-Object-<i>``,
``LIBERO-Goal-<i>``. The env is a thin adapter over :func:`flip_rl.envs.libero.make_libero_env`, so the
observations are the same (``info`` carries the language instruction, success and init state id).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from flip_rl.envs.gym_ids import SUITE_IDS, gym_id, register_gym_envs
from flip_rl.envs.libero import make_libero_env

__all__ = ["SUITE_IDS", "LiberoGymEnv", "gym_id", "register_gym_envs"]


class LiberoGymEnv(gym.Env):
    """A LIBERO task with gymnasium's API (numpy in, numpy out)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        suite: str = "libero_10",
        task_id: int = 0,
        image_size: int = 64,
        views: Sequence[str] = ("agentview", "robot0_eye_in_hand"),
        render_mode: str | None = None,
        **kwargs: Any,
    ):
        self._env = make_libero_env(suite, task_id, image_size=image_size, views=tuple(views), **kwargs)
        self.render_mode = render_mode
        spec = self._env.observation_spec["obs"]
        spaces = {
            "proprio": gym.spaces.Box(-np.inf, np.inf, tuple(spec["proprio"].shape), np.float32),
            "sim_state": gym.spaces.Box(-np.inf, np.inf, tuple(spec["sim_state"].shape), np.float64),
        }
        if "pixels" in spec.keys():
            spaces["pixels"] = gym.spaces.Box(0, 255, tuple(spec["pixels"].shape), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        low = self._env.action_spec.space.low.numpy()
        high = self._env.action_spec.space.high.numpy()
        self.action_space = gym.spaces.Box(low, high, low.shape, np.float32)
        self.language_instruction = self._env.instruction
        self._last: dict[str, np.ndarray] | None = None

    @property
    def torchrl_env(self) -> Any:
        """The underlying TorchRL env (:class:`flip_rl.envs.libero.FlipLiberoEnv`)."""
        return self._env

    def _obs(self, td: Any) -> dict[str, np.ndarray]:
        obs = {k: td["obs", k].numpy() for k in self.observation_space.spaces}
        self._last = obs
        return obs

    def _info(self, td: Any) -> dict[str, Any]:
        return {
            "language_instruction": self.language_instruction,
            "success": bool(td["success"].item()),
            "init_state_id": int(td["init_state_id"].item()),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        if options and "init_state_id" in options:
            self._env.set_init_state_id(int(options["init_state_id"]))
        td = self._env.reset()
        return self._obs(td), self._info(td)

    def step(self, action):
        td = TensorDict({"action": torch.as_tensor(np.asarray(action), dtype=torch.float32)}, batch_size=[])
        out = self._env.step(td)["next"]
        return (
            self._obs(out),
            float(out["reward"].item()),
            bool(out["terminated"].item()),
            bool(out["truncated"].item()),
            self._info(out),
        )

    def render(self):
        if self._last is None or "pixels" not in self._last:
            return None
        return np.ascontiguousarray(self._last["pixels"][0].transpose(1, 2, 0))  # first view, H×W×3

    def close(self):
        self._env.close()
