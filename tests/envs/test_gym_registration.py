"""gymnasium ids for LIBERO tasks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import flip_rl.envs  # noqa: F401  (registers the ids)
from flip_rl.envs.gym_registration import gym_id


def test_ids_registered():
    assert gym_id("libero_10", 0) == "flip_rl/LIBERO-10-0"
    for env_id in (
        "flip_rl/LIBERO-10-0",
        "flip_rl/LIBERO-10-9",
        "flip_rl/LIBERO-90-89",
        "flip_rl/LIBERO-Goal-3",
    ):
        assert env_id in gym.registry
    spec = gym.registry["flip_rl/LIBERO-10-7"]
    assert spec.kwargs == {"suite": "libero_10", "task_id": 7}


@pytest.mark.slow
def test_make_reset_step_without_cameras():
    env = gym.make("flip_rl/LIBERO-10-0", views=(), settle_steps=2, env_kwargs={"hard_reset": False})
    try:
        obs, info = env.reset(options={"init_state_id": 2})
        assert set(obs) == {"proprio", "sim_state"} and obs["proprio"].dtype == np.float32
        assert info["init_state_id"] == 2 and "basket" in info["language_instruction"]
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(np.zeros(7, dtype=np.float32))
        assert reward == 0.0 and not terminated and not truncated and obs["sim_state"].shape == (123,)
    finally:
        env.close()
