"""Recovery demos: the policy acts, the scripted expert takes over from states it reached (DAgger's data).

    flip-rl recover --ckpt runs/dp/policy --out runs/dp/recovery --tasks 5 --init-states 0-29 --per-episode 2
    flip-rl annotate --hdf5 runs/dp/recovery --tracker opencv --out STORE   # beside the original demos

Behaviour cloning trains on the expert's states only; in closed loop the policy drifts into states no demo
shows (off-centre above the object, pressing on it, an empty grasp) and has learnt nothing there. Here:

1. the policy runs one closed-loop episode from each of ``init_states`` (its training states: never the
   ones a closed-loop figure is reported on), keeping each step's MuJoCo state and fixture poses;
2. from each episode, ``per_episode`` takeover steps are spread evenly after ``min_step`` over a window:
   ``"before_lift"`` (default), the steps before any object was lifted (every object within
   ``lift_tolerance`` of its height at the episode's start): approaches, misses, presses and empty grasps;
   or ``"whole_episode"``, carries and placements too (the experts resume from what the scene shows: an
   object in the hand is carried on, :mod:`flip_rl.envs.experts.libero_10`);
3. the task's scripted expert runs from each takeover state (:func:`flip_rl.rollouts.demos.collect_task`
   with ``start_states``); its successful episodes are written as LIBERO demos to ``out``
   (``init_state_id`` = ``START_STATE_BASE`` + a running index; ``takeover_of`` / ``takeover_step`` name
   the policy episode and step), ready for annotation into a store.

The takeover plan (which episode, which step, its state) is written to ``out/takeovers.json`` before the
expert runs, and a rerun with the same ``out`` reuses it and the demos already written: an interruption in
the expert's part loses at most the episode in flight. The policy's episodes are not kept one by one: an
interruption before the plan is written runs them all again.
"""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flip_rl.config import FlipConfig, load_config
from flip_rl.data.schema import FIXTURE_POSE, SIM_STATE
from flip_rl.envs.experts.rollout import make_state_env
from flip_rl.envs.experts.scene import Scene
from flip_rl.envs.libero import START_STATE_BASE
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import libero_agent_env, make_agent, run_task_parallel
from flip_rl.io import write_text_atomic
from flip_rl.rollouts.demos import collect_task

PLAN_FILE = "takeovers.json"
WINDOWS = ("before_lift", "whole_episode")


def first_lift_step(suite: str, task_id: int, states: np.ndarray, tolerance: float = 0.02) -> int:
    """The first step t of ``states`` (T×S flattened MuJoCo states) at which an object of the task stands
    more than ``tolerance`` m above its height at step 0; T if none ever does."""
    states = np.asarray(states, dtype=np.float64)
    env = make_state_env(suite, task_id)
    try:
        env.reset()
        scene = Scene(env)
        sim = scene.sim
        if states.ndim != 2 or states.shape[1] != sim.get_state().flatten().shape[0]:
            raise InputError(f"states: expected T×{sim.get_state().flatten().shape[0]}, got {states.shape}")
        names = scene.objects()
        z0 = None
        for t, state in enumerate(states):
            sim.set_state_from_flattened(state)
            sim.forward()
            z = np.array([scene.pos(n)[2] for n in names])
            if z0 is None:
                z0 = z
            elif (z - z0 > tolerance).any():
                return t
        return len(states)
    finally:
        env.close()


def check_window(window: str) -> None:
    """Refuse a takeover window that is not one of ``WINDOWS``, naming it."""
    if window not in WINDOWS:
        raise InputError(f"takeover window {window!r}; expected one of {list(WINDOWS)}")


def takeover_steps(end: int, per_episode: int, min_step: int = 10) -> list[int]:
    """``per_episode`` steps spread evenly over ``[min_step, end)`` (fewer if it is shorter); ``end`` is the
    first lift or the episode's length (the takeover window)."""
    if per_episode < 1:
        raise InputError(f"per_episode={per_episode}: expected >= 1")
    last = end - 1
    if last < min_step:
        return []
    span = np.linspace(min_step, last, per_episode + 2)[1:-1] if per_episode > 1 else [(min_step + last) / 2]
    return sorted({int(round(t)) for t in span})


def plan_takeovers(
    suite: str,
    task_id: int,
    episodes: dict[int, Any],
    per_episode: int,
    min_step: int = 10,
    lift_tolerance: float = 0.02,
    window: str = "before_lift",
) -> list[dict[str, Any]]:
    """Policy episodes (init state -> TensorDict[T] with sim state and fixture poses) → takeover records:
    ``{"takeover_of", "takeover_step", "first_lift", "state", "fixture_pose"}`` (lists, JSON-ready), spread
    over ``window`` (module docstring)."""
    check_window(window)
    plan = []
    for init in sorted(episodes):
        traj = episodes[init]
        states = traj.get(SIM_STATE).double().numpy()
        lift = first_lift_step(suite, task_id, states, lift_tolerance)
        end = lift if window == "before_lift" else len(states)
        for t in takeover_steps(end, per_episode, min_step):
            plan.append(
                {
                    "takeover_of": int(init),
                    "takeover_step": int(t),
                    "first_lift": int(lift),
                    "state": states[t].tolist(),
                    "fixture_pose": traj.get(FIXTURE_POSE)[t].double().numpy().tolist(),
                }
            )
    return plan


def run_policy_episodes(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    suite: str,
    task_id: int,
    init_states: Sequence[int],
    workers: int,
) -> tuple[list[dict[str, Any]], dict[int, Any]]:
    """One closed-loop episode of the policy per init state; (results, init state -> steps kept)."""
    agent = make_agent(cfg, policy_ckpt, device=cfg.device)
    make_env = functools.partial(
        libero_agent_env, cfg, suite, agent.policy.dims.image_size, 0, int(task_id), list(init_states)
    )
    kept: dict[int, Any] = {}

    def seeds(init: int) -> tuple[int, int]:
        offset = 1000 * int(task_id) + int(init)
        return cfg.seed + offset, cfg.planner.seed + offset

    results = run_task_parallel(
        agent, make_env, workers, list(init_states), seeds, desc=f"policy task {task_id}", keep=kept
    )
    return results, kept


def collect_recovery(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    out: str | Path,
    task_id: int,
    init_states: Sequence[int],
    *,
    per_episode: int = 2,
    min_step: int = 10,
    lift_tolerance: float = 0.02,
    workers: int = 1,
    window: str = "before_lift",
) -> dict[str, Any]:
    """The three steps of the module docstring for one task; returns a summary (also ``out/summary.json``)."""
    check_window(window)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    suite = cfg.env.suite
    plan_path = out / PLAN_FILE
    policy_results: list[dict[str, Any]] = []
    if plan_path.exists():
        saved = json.loads(plan_path.read_text())
        if saved.get("task_id") != int(task_id):
            raise InputError(f"{plan_path}: planned for task {saved.get('task_id')}, not {task_id}")
        if saved.get("window", "before_lift") != window:
            raise InputError(
                f"{plan_path}: planned with takeover window {saved.get('window', 'before_lift')!r}, not "
                f"{window!r} (another --out, or the same --window)"
            )
        plan = saved["takeovers"]
        policy_results = saved.get("policy_episodes", [])
    else:
        policy_results, kept = run_policy_episodes(cfg, policy_ckpt, suite, task_id, init_states, workers)
        plan = plan_takeovers(suite, task_id, kept, per_episode, min_step, lift_tolerance, window)
        record = {
            "task_id": int(task_id),
            "policy": str(policy_ckpt),
            "init_states": [int(i) for i in init_states],
            "per_episode": int(per_episode),
            "min_step": int(min_step),
            "lift_tolerance": float(lift_tolerance),
            "window": window,
            "policy_episodes": policy_results,
            "takeovers": plan,
        }
        write_text_atomic(plan_path, json.dumps(record))
    if not plan:
        raise InputError(f"no takeover states: every policy episode lifted an object before step {min_step}")
    start_states = {
        START_STATE_BASE + k: (np.asarray(p["state"]), np.asarray(p["fixture_pose"]))
        for k, p in enumerate(plan)
    }
    summary = collect_task(
        suite,
        int(task_id),
        len(plan),
        out,
        image_size=cfg.env.image_size,
        views=cfg.env.views,
        env_cfg=cfg.env,
        collect_cfg=cfg.collect,
        workers=workers,
        start_states=start_states,
    )
    summary["policy_success"] = f"{sum(r['success'] for r in policy_results)}/{len(policy_results)}"
    summary["takeovers"] = len(plan)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def parse_ids(text: str) -> list[int]:
    """``"0-29"`` / ``"0,3,5-7"`` → ids."""
    ids: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        try:
            ids.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
        except ValueError:
            raise InputError(f"--init-states {text!r}: expected ids such as 0-29 or 0,3,5-7") from None
    if not ids:
        raise InputError(f"--init-states {text!r}: no ids")
    return ids


def cli_recover(args: argparse.Namespace) -> int:
    cfg = load_config(args.preset, list(args.overrides))
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    for task_id in args.tasks:
        out = Path(args.out) if len(args.tasks) == 1 else Path(args.out) / f"task{task_id}"
        summary = collect_recovery(
            cfg,
            args.ckpt,
            out,
            int(task_id),
            parse_ids(args.init_states),
            per_episode=args.per_episode,
            min_step=args.min_step,
            workers=args.workers,
            window=args.window,
        )
        print(
            f"[recover] task {task_id}: policy {summary['policy_success']}; {summary['takeovers']} takeovers, "
            f"{summary['added']} recovery demos -> {summary['file']}"
        )
    return 0
