"""Benchmark of the action module: cvae vs its ablations (abs, noaux) and the diffusion variant.

Trains every variant with the same preset and step budget on the same clip store's train episodes, then
scores prior samples on its held-out (val) episodes; prints one table and writes it, with the command, to
``benchmarks/results/action.md``. A "static" row (every point predicted to stay put) is the floor to beat.

    python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate]   # once: LIBERO demos -> RUN/store
    python benchmarks/action.py --store RUN --steps 400                    # RUN, or any clip store STORE
    python benchmarks/action.py --synthetic --steps 20 --variants cvae     # no LIBERO: a write_synthetic_store

``--store`` is a clip store or a recipe run directory (its ``store/``). The variants train into ``--run-dir``
(default ``runs/bench_action``, made if missing; a rerun resumes each variant's training).

Metrics (flip_rl.metrics.flow): ADE / LTDR over moving (point, step) pairs (true step length >= 1 px),
ADE over all pairs, oracle best-of-N ADE over moving pairs, and generation time per flow (batched).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import torch

from flip_rl.config import load_config
from flip_rl.data.schema import FLOW_POINTS
from flip_rl.io import write_text_atomic
from flip_rl.metrics.flow import flow_metrics
from flip_rl.testing.benchmark_args import check_work_dir, resolve_store
from flip_rl.trainers.action import (
    evaluate_module,
    load_action_module,
    open_store,
    train,
    validation_batches,
)

VARIANTS = ("cvae", "abs", "noaux", "diffusion")


def static_baseline(batches: list, threshold_px: float) -> dict[str, float]:
    """Metrics of predicting no motion (every future point = its query point)."""
    gt = torch.cat([b.get(FLOW_POINTS).float() for b in batches])
    static = gt[:, :, :1].expand_as(gt)
    return flow_metrics(static, gt, threshold_px)


def store_summary(store) -> str:
    try:
        train_ids, val_ids = store.episode_ids("train"), store.episode_ids("val")
        tasks = [t.get("language_instruction", "?") for t in store.tasks]
        meta = store.meta
        return (
            f"{len(train_ids)} train / {len(val_ids)} held-out episodes "
            f"({store.num_frames('train')} / {store.num_frames('val')} frames), tasks: {tasks}; "
            f"image {meta.get('image_size')} px, views {meta.get('views')}, grid {meta.get('grid')}, "
            f"horizon {meta.get('horizon')}"
        )
    except Exception as e:  # a store-like object without these methods
        return f"(store summary unavailable: {e})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--store", help="a clip store, or a recipe run directory RUN (uses RUN/store)")
    src.add_argument("--synthetic", action="store_true", help="use a write_synthetic_store (no LIBERO)")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument(
        "--eval-batches", type=int, default=8, help="held-out batches (of train.batch_size) scored"
    )
    p.add_argument(
        "--run-dir", default="runs/bench_action", help="where the variants train (made if missing)"
    )
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "action.md"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("overrides", nargs="*", default=[], help="config overrides key=value")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])])

    check_work_dir(p, args.run_dir)
    note = ""
    if not args.synthetic:
        store_path = resolve_store(p, args.store)
    else:
        from flip_rl.testing.stores import write_synthetic_store

        cfg0 = load_config(args.preset, args.overrides)
        store_path = Path(args.run_dir) / "synthetic_store"
        if not (store_path / "meta.json").exists() and not store_path.exists():
            write_synthetic_store(
                store_path,
                tasks=2,
                episodes_per_task=6,
                length=40,
                image_size=cfg0.env.image_size,
                views=len(cfg0.env.views),
                grid=cfg0.annotate.grid,
                horizon=cfg0.annotate.horizon,
                history=cfg0.data.history,
                language_encoder="hash:384",
            )
        note += "Synthetic store (moving squares, exact flows), not LIBERO. "

    rows = []
    base_overrides = [
        *args.overrides,
        f"action.train.steps={args.steps}",
        f"action.val_batches={args.eval_batches}",
    ]
    for variant in args.variants:
        cfg = load_config(args.preset, [*base_overrides, f"action.variant={variant}"])
        store = open_store(str(store_path), cfg)
        run_dir = Path(args.run_dir) / variant
        print(f"== {variant}: training {args.steps} steps ({run_dir})", flush=True)
        t0 = time.perf_counter()
        result = train(cfg, store, run_dir)
        seconds = time.perf_counter() - t0
        module = load_action_module(run_dir)
        batches = validation_batches(store, cfg.action, seed=1234)
        metrics = evaluate_module(module, batches, cfg.action.eval_samples, cfg.action.moving_threshold_px, 0)
        metrics.update(variant=variant, train_s=seconds, steps=result["steps"], params=result["parameters"])
        print(json.dumps(metrics), flush=True)
        rows.append(metrics)
    store = open_store(str(store_path), load_config(args.preset, base_overrides))
    cfg = load_config(args.preset, base_overrides)
    static = static_baseline(validation_batches(store, cfg.action, seed=1234), cfg.action.moving_threshold_px)

    n = cfg.action.eval_samples
    header = (
        f"| variant | steps | params | train s | ADE moving (px) | LTDR moving | ADE all (px) | "
        f"best-of-{n} ADE moving (px) | spread of {n} (px) | ms / sample |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['variant']} | {r['steps']} | {r['params']:,} | {r['train_s']:.0f} | {r['ade_moving']:.3f} | "
        f"{r['ltdr_moving']:.3f} | {r['ade_all']:.3f} | {r.get('ade_moving_best', float('nan')):.3f} | "
        f"{r.get('sample_spread_px', float('nan')):.3f} | "
        f"{r['ms_per_sample']:.2f} |"
        for r in rows
    ]
    lines.append(
        f"| static (no motion) | – | – | – | {static['ade_moving']:.3f} | {static['ltdr_moving']:.3f} | "
        f"{static['ade_all']:.3f} | – | – | – |"
    )
    table = header + "\n".join(lines)
    print("\n" + table)
    body = (
        f"# Action module benchmark\n\n{note}\n\nCommand: `{command}`\n\n"
        f"Date: {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC. Machine: {platform.machine()}, "
        f"{os.cpu_count()} CPU cores, no GPU used, torch threads {args.threads}; load average "
        f"{load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end (other jobs make times indicative).\n\n"
        f"Store: `{store_path}`: {store_summary(store)}.\n\n"
        f"Each variant: preset `{args.preset}`, {args.steps} AdamW steps of batch {cfg.action.train.batch_size}, "
        f"EMA weights scored on {args.eval_batches} held-out batches ({args.eval_batches * cfg.action.train.batch_size} "
        f"samples, fixed seed), one prior sample each (z ~ N(0, I) / diffusion noise); "
        f"moving = (point, step) pairs whose true step length is >= {cfg.action.moving_threshold_px} px "
        f"({static['moving_fraction']:.1%} of pairs); best-of-{n} is an oracle choice among {n} samples; spread = mean distance of a sample's "
        f"points from the mean of the {n} samples (how much proposals differ); "
        f"ms / sample = generate() wall time per flow, {n} samples × batch {cfg.action.train.batch_size} "
        f"per call.\n\n{table}\n"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, body)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
