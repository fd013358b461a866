"""Shared LIBERO fixtures: building a LIBERO scene costs seconds, so tests share one per kind."""

from __future__ import annotations

import pytest

SIZE = 32


@pytest.fixture(scope="session")
def renderer():
    from flip_rl.envs.replay import StateRenderer

    r = StateRenderer("libero_10", 0, image_size=SIZE, depth=True, segmentation=True)
    yield r
    r.close()


@pytest.fixture(scope="session")
def pixel_env():
    from flip_rl.envs.libero import make_libero_env

    env = make_libero_env("libero_10", 0, image_size=SIZE, init_state_id=1)
    yield env
    env.close()
