"""Collects stand-in-expert demos of LIBERO-10 task 0 until killed; used by test_demos_faults.py.

    python collect_kill_worker.py OUT MARKER MOMENT EPISODES

The stand-in expert "succeeds" after 4 steps on even init states and fails on odd ones (as in
test_demos.py). Once the demo file holds one episode, the worker stops (touching MARKER, then sleeping until
killed) at MOMENT: ``mid_episode`` (step 3 of a later episode, nothing being written) or ``mid_write``
(inside the next append to the demo file, after its datasets were written into the temporary copy and
before the rename). ``none`` runs to the end.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from flip_rl.envs.experts.base import ScriptedExpert

TASK = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
SIZE = 16
VIEWS = ["agentview", "robot0_eye_in_hand"]
FIRST_INIT_STATE = 3


class StandInExpert(ScriptedExpert):
    """Moves the arm down a little for 6 steps; calls ``on_step(step)`` after choosing each action."""

    def __init__(self, task_name: str, on_step=None):
        super().__init__(task_name)
        self.steps = 0
        self.on_step = on_step

    def reset(self, env):
        super().reset(env)
        self.steps = 0

    def act(self, obs):
        self.steps += 1
        if self.on_step is not None:
            self.on_step(self.steps)
        return np.array([0.0, 0.0, -0.3, 0.0, 0.0, 0.0, -1.0])

    @property
    def finished(self) -> bool:
        return self.steps >= 6


def install_fake_success(patch, on_step=None):
    """Patch LIBERO's success check (via ``patch(obj, name, value)``, e.g. ``monkeypatch.setattr``) so the
    stand-in expert succeeds after 4 steps on even init states; returns the expert factory."""
    from libero.libero.envs.env_wrapper import ControlEnv

    from flip_rl.envs import libero as libero_mod

    state = {"expert": None, "even": False}

    def factory(suite, task_id):
        state["expert"] = StandInExpert(TASK, on_step)
        return state["expert"]

    def check_success(self):
        e = state["expert"]
        return e is not None and e.steps >= 4 and state["even"]

    original = libero_mod.FlipLiberoEnv._select_init_state

    def select(self):
        out = original(self)
        state["even"] = self._current_init_state_index % 2 == 0
        return out

    patch(ControlEnv, "check_success", check_success)
    patch(libero_mod.FlipLiberoEnv, "_select_init_state", select)
    return factory


def collect_kwargs(factory) -> dict:
    """The collect_demos keyword arguments shared by the worker and the test's rerun."""
    from flip_rl.config import CollectConfig, EnvConfig

    return dict(
        image_size=SIZE,
        views=VIEWS,
        init_state_offset=FIRST_INIT_STATE,
        collect_cfg=CollectConfig(
            max_steps=12, steps_after_finished=2, frames_per_batch=8, max_attempts_factor=2
        ),
        env_cfg=EnvConfig(settle_steps=2),
        expert_factory=factory,
        env_kwargs={"hard_reset": False},
        progress=False,
        log=lambda s: None,
    )


def _demo_count(path: Path) -> int:
    import h5py

    if not path.exists():
        return 0
    with h5py.File(path, "r") as f:
        return len([k for k in f["data"] if k.startswith("demo_")])


def _stop_here(marker: Path) -> None:
    marker.write_text("stopped")
    time.sleep(600)  # until the test kills this process


def main(out: str, marker: str, moment: str, episodes: int) -> None:
    from flip_rl.rollouts.demos import collect_demos

    out_dir, marker_path = Path(out), Path(marker)
    demo = out_dir / f"{TASK}_demo.hdf5"

    def on_step(step: int) -> None:
        if moment == "mid_episode" and step == 3 and _demo_count(demo) >= 1:
            _stop_here(marker_path)

    def setattr_(obj, name, value):
        setattr(obj, name, value)

    factory = install_fake_success(setattr_, on_step)
    if moment == "mid_write":
        from flip_rl.data import hdf5

        write_demo = hdf5._write_demo

        def slow_write_demo(data, name, episode):
            n = write_demo(data, name, episode)
            into_temp_copy = Path(data.file.filename).name.startswith(f".{demo.name}.")
            if into_temp_copy and name != "demo_0":  # the 2nd demo, written into the file's temp copy
                data.file.flush()
                _stop_here(marker_path)
            return n

        hdf5._write_demo = slow_write_demo
    collect_demos("libero_10", [0], episodes, out=out_dir, **collect_kwargs(factory))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))
