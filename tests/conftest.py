"""Shared LIBERO fixtures: building a LIBERO scene costs seconds, so tests share one per kind."""

from __future__ import annotations

import pytest

SIZE = 32  # image size of the shared renderer and env


@pytest.fixture(scope="session")
def _session_renderer():
    from flip_rl.envs.replay import StateRenderer

    r = StateRenderer("libero_10", 0, image_size=SIZE, depth=True, segmentation=True)
    yield r
    r.close()


@pytest.fixture
def renderer(_session_renderer):
    """LIBERO-10 task 0, both views, depth and segmentation, at SIZE px (reset before each test)."""
    _session_renderer.set_image_size(SIZE)
    _session_renderer.depth = _session_renderer.segmentation = True
    return _session_renderer


@pytest.fixture(scope="session")
def pixel_env():
    """LIBERO-10 task 0, both views at SIZE px, fixed init state 1; soft resets (fast) unless a test
    sets ``env.raw_env.env.hard_reset = True`` (LIBERO's default: rebuild the simulator at each reset)."""
    from flip_rl.envs.libero import make_libero_env

    env = make_libero_env("libero_10", 0, image_size=SIZE, init_state_id=1, env_kwargs={"hard_reset": False})
    yield env
    env.close()


@pytest.fixture(scope="module")
def one_thread():
    """Run a test module with one torch thread (heavy CPU tests on a shared 2-core machine)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
