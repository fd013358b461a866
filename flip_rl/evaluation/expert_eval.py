"""The scripted expert acting in the closed loop's env settings: the acting ladder's ``expert`` row.

    result = evaluate_expert(cfg, "runs/tiny/ladder/expert")

Per task, one episode per init state (the closed loop's: ``eval.init_state_offset`` on, or an explicit
``init_state_ids`` list), in a camera-less LIBERO env with the closed loop's settle steps and step limit
(``eval.max_episode_steps``, else ``env.max_episode_steps``) and the task's scripted expert inside
(:func:`flip_rl.envs.experts.make_expert`): the action of each step is the env's ``"expert_action"``. An
episode ends at the first successful step, at the step limit, or ``collect.steps_after_finished`` steps
after the expert's plan ended (it only idles then). Before each episode NumPy's global RNG is seeded
``cfg.seed + 1000·task + init state`` (where robosuite places the jointless fixtures), so it is reproducible.

Each finished episode goes to ``out_dir/episodes.jsonl`` at once, in the closed loop's format (a header with
the setting, then one line per episode: task, init_state, success, length in steps, seconds and the time
split: ``planning_seconds`` 0, ``control_seconds`` the expert's own computation, ``env_seconds`` the rest),
so a rerun after an interruption runs only the episodes not in the file (none twice, none lost).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tensordict.nn import TensorDictModule
from torch import nn

from flip_rl.config import FlipConfig
from flip_rl.data.schema import ACTION, EXPERT_ACTION, SUCCESS
from flip_rl.envs import libero_tasks
from flip_rl.envs.experts import make_expert
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.libero import make_libero_env
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import (
    EPISODES_FILE,
    append_line,
    check_init_state_ids,
    check_init_states,
    open_episode_log,
    summarize,
)
from flip_rl.io import exclusive_lock, write_text_atomic

ACTOR = "scripted expert"


class TimedExpert(ScriptedExpert):
    """A scripted expert that sums the wall time of its ``act`` calls in ``seconds`` (s)."""

    def __init__(self, expert: ScriptedExpert):
        super().__init__(expert.task_name)
        self.expert = expert
        self.seconds = 0.0

    def reset(self, env: Any) -> None:
        super().reset(env)
        self.expert.reset(env)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t0 = time.perf_counter()
        try:
            return self.expert.act(obs)
        finally:
            self.seconds += time.perf_counter() - t0

    @property
    def finished(self) -> bool:
        return self.expert.finished


def expert_env(cfg: FlipConfig, suite: str, task_id: int, init_state_ids: list[int]) -> Any:
    """The camera-less LIBERO env of ``suite``/``task_id`` with its :class:`TimedExpert` inside (as
    ``env.expert``), the closed loop's settle steps and step limit, starting at ``init_state_ids`` in turn."""
    env = make_libero_env(
        suite,
        int(task_id),
        views=(),
        settle_steps=cfg.env.settle_steps,
        max_episode_steps=cfg.eval.max_episode_steps or cfg.env.max_episode_steps,
        expert=TimedExpert(make_expert(suite, int(task_id))),
        expert_idle_steps=cfg.collect.steps_after_finished,
        init_state_mode="cycle",
    )
    env.set_init_state_sequence(init_state_ids)
    return env


def expert_policy() -> TensorDictModule:
    """The policy that executes the in-env expert's action: ``"expert_action"`` copied to ``"action"``."""
    return TensorDictModule(nn.Identity(), in_keys=[EXPERT_ACTION], out_keys=[ACTION])


def expert_setting(
    cfg: FlipConfig, suite: str, tasks: Sequence[int], init_state_ids: Mapping[int, Sequence[int]] | None
) -> dict[str, Any]:
    """What the expert's episodes depend on (the episode log's header, checked on resume)."""
    setting: dict[str, Any] = {
        "actor": ACTOR,
        "suite": suite,
        "tasks": [int(t) for t in tasks],
        "init_state_offset": None if init_state_ids is not None else int(cfg.eval.init_state_offset),
        "max_episode_steps": int(cfg.eval.max_episode_steps or cfg.env.max_episode_steps),
        "settle_steps": int(cfg.env.settle_steps),
        "steps_after_finished": int(cfg.collect.steps_after_finished),
        "seed": int(cfg.seed),
    }
    if init_state_ids is not None:
        setting["init_state_ids"] = {str(t): [int(i) for i in init_state_ids.get(int(t), ())] for t in tasks}
    return setting


def run_expert_episodes(
    env: Any,
    init_states: Sequence[int],
    seed: Callable[[int], int],
    on_episode: Callable[[dict[str, Any]], None],
) -> list[dict[str, Any]]:
    """One ``env.rollout`` of the in-env expert per init state of ``init_states`` (the env starts them in this
    order); each episode's result is passed to ``on_episode`` as it ends. ``seed(i)``: NumPy's seed for init
    state ``i``."""
    policy = expert_policy()
    limit = int(getattr(env, "max_episode_steps", None) or 10_000) + 1
    out = []
    for init in init_states:
        np.random.seed(seed(int(init)) % 2**32)
        timer = getattr(env, "expert", None)
        expert0 = getattr(timer, "seconds", 0.0)
        t0 = time.perf_counter()
        traj = env.rollout(limit, policy, break_when_any_done=True)
        seconds = time.perf_counter() - t0
        if "init_state_id" in traj.keys() and int(traj.get("init_state_id")[0].item()) != int(init):
            raise RuntimeError(
                f"expert env started init state {int(traj.get('init_state_id')[0].item())}, asked {int(init)}"
            )
        control = getattr(timer, "seconds", 0.0) - expert0
        result = {
            "init_state": int(init),
            "success": bool(traj.get(("next", SUCCESS)).any()),
            "length": int(traj.shape[0]),
            "planning_seconds": 0.0,
            "control_seconds": control,
            "seconds": seconds,
            "env_seconds": seconds - control,
        }
        out.append(result)
        on_episode(result)
    return out


def _libero_count(suite: str, task_id: int) -> int:
    return len(libero_tasks.init_states(suite, int(task_id)))


def evaluate_expert(
    cfg: FlipConfig,
    out_dir: str | Path,
    *,
    suite: str | None = None,
    tasks: list[int] | None = None,
    episodes: int | None = None,
    init_state_ids: Mapping[int, Sequence[int]] | None = None,
    restart: bool = False,
    make_env: Callable[[int, list[int]], Any] | None = None,
    num_init_states: Callable[[int], int] | None = None,
) -> dict[str, Any]:
    """Success of the scripted expert on ``tasks`` of ``suite`` (defaults from ``cfg.env`` / ``cfg.eval``),
    one episode per init state, resumable in ``out_dir`` (module docstring); writes ``out_dir/closed_loop.json``
    (the pooled result, as the closed loop's) and returns it.

    ``make_env(task_id, init_state_ids)`` (an env whose steps carry ``"expert_action"`` and ``"success"``,
    starting the given init states in turn) and ``num_init_states(task_id)`` replace LIBERO's (tests)."""
    suite = suite or cfg.env.suite
    tasks = [int(t) for t in (cfg.env.tasks if tasks is None else tasks)]
    episodes = int(cfg.eval.episodes_per_task if episodes is None else episodes)
    if episodes < 1:
        raise InputError(f"episodes={episodes}; expected >= 1")
    offset = int(cfg.eval.init_state_offset)
    count = num_init_states or functools.partial(_libero_count, suite)
    if init_state_ids is None:
        check_init_states(suite, tasks, episodes, offset, count)
        wanted = {t: list(range(offset, offset + episodes)) for t in tasks}
    else:
        wanted = check_init_state_ids(suite, tasks, episodes, init_state_ids, count)
    if make_env is None:
        make_env = functools.partial(expert_env, cfg, suite)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = out / EPISODES_FILE
    per_task: dict[str, list[dict[str, Any]]] = {}
    with exclusive_lock(out / f".{EPISODES_FILE}.lock", "expert evaluation", wait=False):
        info = {"started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
        done = open_episode_log(log, expert_setting(cfg, suite, tasks, init_state_ids), info, restart=restart)
        resumed = 0
        for task_id in tasks:
            key = f"{suite}/{task_id}"
            have: dict[int, dict[str, Any]] = {}
            for r in done:
                if r.get("task") == key and r.get("init_state") in wanted[task_id]:
                    have.setdefault(int(r["init_state"]), r)
            resumed += len(have)
            todo = [i for i in wanted[task_id] if i not in have]
            new: list[dict[str, Any]] = []
            if todo:

                def record(result: dict[str, Any], key: str = key) -> None:
                    result["task"] = key
                    append_line(log, result)

                env = make_env(task_id, todo)
                try:
                    new = run_expert_episodes(
                        env, todo, lambda i, t=task_id: cfg.seed + 1000 * t + i, on_episode=record
                    )
                finally:
                    env.close()
            per_task[key] = sorted([*have.values(), *new], key=lambda r: r["init_state"])
    result = {
        "actor": ACTOR,
        "suite": suite,
        "init_state_offset": offset if init_state_ids is None else None,
        "init_state_ids": {f"{suite}/{t}": ids for t, ids in wanted.items()},
        "resumed": resumed,
        **summarize(per_task),
        "per_episode": per_task,
    }
    write_text_atomic(out / "closed_loop.json", json.dumps(result, indent=2))
    return result
