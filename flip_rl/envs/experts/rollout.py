"""Run a scripted expert in a camera-less LIBERO env (~12–17 ms per step): build, reset, settle, roll out.

Success follows LIBERO's rule (``env.check_success()``; the first successful step ends the episode).
``run_expert_episode`` can go on after that until the expert has finished its plan (released and
retreated) and report whether the success still holds then.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.errors import InputError

SETTLE_ACTION = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def libero_task(suite: str, task_id: int) -> Any:
    """LIBERO's task record (name, language, bddl file) for ``suite``/``task_id``."""
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise InputError(f"suite {suite!r} is not a LIBERO suite; expected one of {sorted(suites)}")
    bench = suites[suite]()
    if not 0 <= task_id < bench.n_tasks:
        raise InputError(f"task_id {task_id} out of range for {suite!r}: expected 0..{bench.n_tasks - 1}")
    return bench.get_task(task_id)


def libero_init_states(suite: str, task_id: int) -> np.ndarray:
    """LIBERO's fixed initial states of the task, (N, state_dim) flattened MuJoCo states."""
    from libero.libero import benchmark

    libero_task(suite, task_id)
    return np.asarray(benchmark.get_benchmark_dict()[suite]().get_task_init_states(task_id))


def make_state_env(suite: str, task_id: int, horizon: int = 10_000) -> Any:
    """LIBERO's ``ControlEnv`` for the task with no cameras and no renderer (OSC_POSE, 20 Hz)."""
    from libero.libero import get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv

    task = libero_task(suite, task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    return ControlEnv(
        bddl_file_name=bddl,
        use_camera_obs=False,
        has_offscreen_renderer=False,
        has_renderer=False,
        camera_names=[],
        horizon=horizon,
        ignore_done=True,
    )


def reset_to_init_state(
    env: Any, init_state: np.ndarray, settle_steps: int = 20, seed: int | None = None
) -> dict[str, np.ndarray]:
    """Reset, load ``init_state`` and settle ``settle_steps`` no-op steps (gripper open); returns obs.

    LIBERO's init states hold only joint states: fixtures without joints (task 5's desk caddy) are
    placed by robosuite's samplers from NumPy's global RNG on every reset, and stay where they were
    drawn. ``seed`` seeds that RNG first, so an episode is reproducible.
    """
    if seed is not None:
        np.random.seed(seed)
    env.reset()
    obs = env.set_init_state(init_state)
    for _ in range(settle_steps):
        obs, _, _, _ = env.step(SETTLE_ACTION)
    return obs


@dataclass
class EpisodeResult:
    """One expert episode: first success (LIBERO's rule), success after the plan, lengths, time."""

    success: bool
    held_success: bool
    length: int  # steps to the first success, or all steps taken if never successful
    total_steps: int  # steps until the plan finished (or the step limit)
    seconds: float


def run_expert_episode(
    env: Any,
    expert: ScriptedExpert,
    init_state: np.ndarray,
    max_steps: int = 1200,
    settle_steps: int = 20,
    until_finished: bool = True,
    seed: int | None = None,
) -> EpisodeResult:
    """Roll ``expert`` out from ``init_state``; with ``until_finished`` go on past the first success.

    ``seed``: see ``reset_to_init_state`` (the jointless fixtures' placement).
    """
    start = time.perf_counter()
    obs = reset_to_init_state(env, init_state, settle_steps, seed=seed)
    expert.reset(env)
    first: int | None = None
    steps = 0
    while steps < max_steps:
        obs, _, _, _ = env.step(expert.act(obs))
        steps += 1
        if first is None and env.check_success():
            first = steps
            if not until_finished:
                break
        if expert.finished:
            break
    held = bool(env.check_success())
    return EpisodeResult(
        success=first is not None,
        held_success=held if first is not None or until_finished else False,
        length=first if first is not None else steps,
        total_steps=steps,
        seconds=time.perf_counter() - start,
    )
