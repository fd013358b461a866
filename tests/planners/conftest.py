"""Fixtures of the planner tests (stand-in modules in :mod:`standins`)."""

import pytest
import torch
from tensordict import TensorDict

from flip_rl.planners.world_model_env import FlipWorldModelEnv

from .standins import make_env, make_start


@pytest.fixture
def env() -> FlipWorldModelEnv:
    torch.manual_seed(0)
    return make_env()


@pytest.fixture
def start() -> TensorDict:
    return make_start()
