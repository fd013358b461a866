"""``flip-rl train MODULE`` / ``flip-rl eval MODULE``: route to ``flip_rl.trainers.<module>``.

Each ``flip_rl.trainers.<module>`` provides ``train(cfg, store, run_dir) -> dict`` and
``evaluate(cfg, store, ckpt, out_dir=None) -> dict``.
"""

from __future__ import annotations

import argparse
import importlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flip_rl.config import apply_threads, load_config
from flip_rl.errors import InputError


def _config(args: argparse.Namespace):
    overrides = list(args.overrides)
    # --suite / --tasks / --episodes are shorthands for the env and eval config fields
    if args.suite is not None:
        overrides.append(f"env.suite={args.suite}")
    if args.tasks:
        overrides.append(f"env.tasks=[{','.join(str(t) for t in args.tasks)}]")
    if args.episodes is not None:
        overrides.append(f"eval.episodes_per_task={args.episodes}")
    cfg = load_config(args.preset, overrides)
    apply_threads(cfg)
    if args.store is not None and not Path(args.store).exists():
        raise InputError(
            f"--store {args.store}: no such clip store (expected a directory made by `flip-rl annotate`)"
        )
    return cfg


def _print(result: dict) -> None:
    summary = {k: v for k, v in result.items() if k not in ("history", "config")}
    print(json.dumps(summary, indent=2, default=str))


def cli_train(args: argparse.Namespace) -> int:
    cfg = _config(args)
    run_dir = args.run_dir or str(Path(cfg.run_dir) / args.module)
    module = importlib.import_module(f"flip_rl.trainers.{args.module}")  # only the trainer named
    result = module.train(cfg, args.store, run_dir)
    _print(result)
    return 0


def cli_eval(args: argparse.Namespace, evaluate: Callable[..., dict[str, Any]] | None = None) -> int:
    """``flip-rl eval MODULE``: ``flip_rl.trainers.<module>.evaluate``, or ``evaluate`` when given (same call)."""
    cfg = _config(args)
    ckpt = args.ckpt or str(Path(args.run_dir or Path(cfg.run_dir) / args.module) / "ckpt")
    if not Path(ckpt).exists():
        raise InputError(f"--ckpt {ckpt}: no such checkpoint directory")
    if evaluate is None:
        evaluate = importlib.import_module(f"flip_rl.trainers.{args.module}").evaluate
    result = evaluate(cfg, args.store, ckpt, out_dir=args.run_dir)
    _print(result)
    return 0
