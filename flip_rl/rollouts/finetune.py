"""Replay-buffer fine-tuning: collect with the agent → annotate → append to the clip store → fine-tune.

    flip-rl finetune --store STORE --ckpt-dir runs/tiny --rounds 2   # runs/tiny/{policy,action,...}

Each round: the acting agent (policy ``ckpt_dir/policy`` + planner over ``ckpt_dir/{action,dynamics,
value}``) runs ``cfg.eval.episodes_per_task`` episodes per task of ``cfg.env.tasks`` with a TorchRL
collector; every episode (success-labelled, actions kept, ``("obs","sim_state")`` recorded) is annotated
by the exact simulator tracker and appended to the store (``source = "rollout/r<round>/..."``); then each
module of ``modules`` continues training from its latest checkpoint for ``finetune_steps`` more steps,
sampling the whole store (demos + rollouts). Success per round goes to ``ckpt_dir/finetune.json``.

Safety: the store is append-only (each episode commits atomically, existing rows are never rewritten),
checkpoints are written atomically, and a round that fails part-way keeps every episode it committed;
rerunning skips the rounds already logged and redoes the unfinished one, reusing the episodes it stored
(found by their ``source``) and collecting only the rest. Fine-tuning continues the network each
checkpoint holds (the policy's variant and widths come from its checkpoint, not from ``cfg.policy``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from flip_rl.agents.agent import ActingAgent
from flip_rl.annotate.tracker import make_tracker
from flip_rl.checkpoint import read_meta
from flip_rl.config import FlipConfig, load_config
from flip_rl.data.schema import (
    ACTION,
    ACTION_MASK,
    DONE,
    FIXTURE_POSE,
    FLOW_POINTS,
    FLOW_VISIBLE,
    LANGUAGE,
    PIXELS,
    PROPRIO,
    SIM_STATE,
    SUCCESS,
)
from flip_rl.data.store import open_store
from flip_rl.envs.replay import StateRenderer
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import make_agent, make_agent_env, run_task, summarize
from flip_rl.io import write_text_atomic
from flip_rl.trainers.policy import policy_config_from_checkpoint

LOG_FILE = "finetune.json"


def rollout_rows(traj: TensorDictBase) -> TensorDict:
    """A collected trajectory (T steps, TorchRL layout) → store rows: the observation at t, the action
    taken at t (labelled), ``("next","done")`` and the success flag reached after it."""
    t = traj.shape[0]
    rows = TensorDict({}, batch_size=[t])
    for key in (PIXELS, PROPRIO, SIM_STATE, FIXTURE_POSE):
        value = traj.get(key, None)
        if value is not None:
            rows.set(key, value)
    rows.set(ACTION, traj.get(ACTION).float())
    rows.set(ACTION_MASK, torch.ones(t, dtype=torch.bool))
    done = torch.zeros(t, dtype=torch.bool)
    done[-1] = True
    rows.set(DONE, done)
    flags = traj.get(("next", SUCCESS), None)
    rows.set(SUCCESS, flags.reshape(t).bool() if flags is not None else torch.zeros(t, dtype=torch.bool))
    return rows


class SimAnnotator:
    """Annotates rollout rows with exact tracks from their simulator states (one renderer per task)."""

    def __init__(self, cfg: FlipConfig, suite: str, image_size: int):
        self.cfg, self.suite, self.image_size = cfg, suite, image_size
        self._trackers: dict[int, Any] = {}

    def __call__(self, rows: TensorDict, task_id: int) -> TensorDict:
        """Add exact flow tracks to ``rows``, rendered with the episode's ``("obs","fixture_pose")`` when the
        rows carry it (so its jointless bodies are where its env placed them)."""
        if SIM_STATE not in rows.keys(True):
            raise InputError("rollout rows lack ('obs','sim_state'): the sim tracker cannot annotate them")
        if task_id not in self._trackers:
            renderer = StateRenderer(
                self.suite,
                task_id,
                image_size=self.image_size,
                views=self.cfg.env.views,
                depth=True,
                segmentation=True,
                antialias=False,
            )
            self._trackers[task_id] = make_tracker(self.cfg.annotate, renderer=renderer)
        if FIXTURE_POSE in rows.keys(True):
            self._trackers[task_id].renderer.set_fixture_poses(rows.get(FIXTURE_POSE)[0].cpu().numpy())
        tracks = self._trackers[task_id].track(
            rows.get(PIXELS),
            grid=self.cfg.annotate.grid,
            horizon=self.cfg.annotate.horizon,
            states=rows.get(SIM_STATE).numpy(),
        )
        rows.set(FLOW_POINTS, tracks.get(FLOW_POINTS))
        rows.set(FLOW_VISIBLE, tracks.get(FLOW_VISIBLE))
        return rows

    def close(self) -> None:
        for tracker in self._trackers.values():
            renderer = getattr(tracker, "renderer", None)
            if renderer is not None and hasattr(renderer, "close"):
                renderer.close()


def _collect_task(
    agent: ActingAgent, make_env: Callable[[int, int], Any], task_id: int, episodes: int, skip: int
) -> list[tuple[dict[str, Any], TensorDict]]:
    """(result, trajectory) of ``episodes`` complete episodes of one task; ``skip``: episodes of this round
    already stored (the env starts that many init states later)."""
    env = make_env(task_id, skip)
    trajs: list[TensorDict] = []
    try:
        results = run_task(agent, env, episodes, desc=f"collect task{task_id}", keep=trajs)
    finally:
        env.close()
    return list(zip(results, trajs, strict=True))


def _stored_result(entry: dict[str, Any]) -> dict[str, Any]:
    """The result of an episode a previous, interrupted run of this round already stored."""
    return {
        "init_state": entry.get("init_state"),
        "success": bool(entry["success"]),
        "length": int(entry["length"]),
        "planning_seconds": 0.0,
        "control_seconds": 0.0,
        "env_seconds": 0.0,
        "seconds": 0.0,
        "resumed": True,
    }


def _continue_training(cfg: FlipConfig, name: str, store: Any, run_dir: Path, steps: int) -> dict[str, Any]:
    """Train module ``name`` for ``steps`` more steps from its latest checkpoint in ``run_dir``."""
    section = getattr(cfg, name)
    done = int(read_meta(run_dir / "ckpt")["step"]) if (run_dir / "ckpt" / "latest").exists() else 0
    if name == "policy" and done:
        # continue the network that was trained (its variant, widths), not the config's defaults
        section = policy_config_from_checkpoint(run_dir / "ckpt", section)
    section = dataclasses.replace(section, train=dataclasses.replace(section.train, steps=done + steps))
    module = importlib.import_module(f"flip_rl.trainers.{name}")  # the trainer of this config module
    summary = module.train(dataclasses.replace(cfg, **{name: section}), store, str(run_dir))
    return {"from_step": done, "to_step": summary.get("steps"), "last_loss": summary.get("last_loss")}


def finetune(
    cfg: FlipConfig,
    store: Any,
    ckpt_dir: str | Path,
    rounds: int = 1,
    *,
    finetune_steps: int | None = None,
    modules: tuple[str, ...] = ("policy",),
    agent: ActingAgent | None = None,
    make_env: Callable[[int], Any] | None = None,
    annotate: Callable[[TensorDict, int], TensorDict] | None = None,
    suite: str | None = None,
) -> dict[str, Any]:
    """Run ``rounds`` rounds of collect → annotate → append → fine-tune (module docstring).

    ``store`` is a path (opened as the policy reads it) or a ClipStore; ``agent`` (used as given, its
    weights not reloaded between rounds) / ``make_env(task_id)`` / ``annotate(rows, task_id)`` replace
    the LIBERO defaults (tests, other envs). ``finetune_steps``
    defaults to a quarter of each module's configured steps. Returns the log (also written to
    ``ckpt_dir/finetune.json``): per round the success rate of the collected episodes, the episodes
    appended and the training steps reached.
    """
    if rounds < 1:
        raise InputError(f"--rounds {rounds}: expected >= 1")
    ckpt_dir = Path(ckpt_dir)
    if not (ckpt_dir / "policy").exists():
        raise InputError(f"--ckpt-dir {ckpt_dir}: no policy/ run directory (train the policy first)")
    suite = suite or cfg.env.suite
    store = open_store(store, cfg)
    log_path = ckpt_dir / LOG_FILE
    log = json.loads(log_path.read_text()) if log_path.exists() else {"rounds": []}
    first = len(log["rounds"])
    own_annotator = None
    try:
        for r in range(first, first + rounds):
            # rebuilt every round so it acts with the weights the last round fine-tuned
            current = agent if agent is not None else make_agent(cfg, ckpt_dir / "policy", ckpt_dir)
            image_size = current.policy.dims.image_size
            if make_env is None:

                def env_fn(t, skip, size=image_size):
                    return make_agent_env(cfg, suite, t, size, cfg.eval.init_state_offset + skip)

            else:

                def env_fn(t, skip):
                    return make_env(t)

            if annotate is None and own_annotator is None:
                own_annotator = SimAnnotator(cfg, suite, image_size)
            annotator = annotate or own_annotator
            added, resumed, per_task = [], [], {}
            for task_id in cfg.env.tasks:
                # a rerun after a failure keeps what this round already stored and collects only the rest
                prefix = f"rollout/r{r}/{suite}/{task_id}/"
                stored = [
                    e
                    for e in store.episodes
                    if str(e.get("source") or "").startswith(prefix) and not e.get("dropped")
                ]
                results = [_stored_result(e) for e in stored]
                resumed += [e["episode"] for e in stored]
                missing = cfg.eval.episodes_per_task - len(stored)
                pairs = _collect_task(current, env_fn, task_id, missing, len(stored)) if missing > 0 else []
                for i, (result, traj) in enumerate(pairs, start=len(stored)):
                    rows = annotator(rollout_rows(traj), task_id)
                    language = traj[LANGUAGE][0] if LANGUAGE in traj.keys() else None
                    eid = store.add_episode(
                        rows,
                        language=str(language) if language is not None else None,
                        success=result["success"],
                        split="train",
                        source=f"{prefix}{i}",
                        init_state=result.get("init_state"),
                    )
                    added.append(eid)
                    results.append(result)
                per_task[f"{suite}/{task_id}"] = results
            summary = summarize(per_task)
            trained = {}
            for name in modules:
                steps = finetune_steps or max(1, getattr(cfg, name).train.steps // 4)
                trained[name] = _continue_training(cfg, name, store, ckpt_dir / name, steps)
            entry = {
                "round": r,
                "success_rate": summary["success_rate"],
                "ci95": summary["ci95"],
                "tasks": summary["tasks"],
                "episodes_added": added,
                "episodes_resumed": resumed,
                "store_rows": len(store),
                "trained": trained,
            }
            log["rounds"].append(entry)
            write_text_atomic(log_path, json.dumps(log, indent=2))
            print(f"finetune round {r}: success {summary['successes']}/{summary['episodes']}")
    finally:
        if own_annotator is not None:
            own_annotator.close()
    return log


def cli_finetune(args: argparse.Namespace) -> int:
    cfg = load_config(args.preset, list(args.overrides))
    if not Path(args.store).exists():
        raise InputError(f"--store {args.store}: no such clip store")
    log = finetune(cfg, args.store, args.ckpt_dir, args.rounds)
    for entry in log["rounds"]:
        print(json.dumps({k: entry[k] for k in ("round", "success_rate", "ci95", "store_rows")}))
    return 0
