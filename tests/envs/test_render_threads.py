"""A camera env stepped from another thread than the one that built its GL context (as TorchRL's RayCollector
does in its threaded actors) renders the same frames, not noise."""

from __future__ import annotations

import threading

import numpy as np

VIEWS = ("agentview", "robot0_eye_in_hand")


def _render(env) -> dict[str, np.ndarray]:
    obs = env._observe(env._env)  # the current state, cameras rendered now
    return {v: np.array(obs[f"{v}_image"]) for v in VIEWS}


def test_rendering_from_another_thread_gives_the_same_frames(pixel_env):
    pixel_env.reset()
    here = _render(pixel_env)
    there: dict = {}
    worker = threading.Thread(target=lambda: there.update(_render(pixel_env)))
    worker.start()
    worker.join()
    back = _render(pixel_env)  # and back in this thread
    for view in VIEWS:
        assert here[view].std() > 5  # a real scene, not a blank frame
        assert np.array_equal(there[view], here[view]), view
        assert np.array_equal(back[view], here[view]), view
