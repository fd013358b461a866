"""Benchmark of the plan-conditioned diffusion policy: variants × DDIM steps, offline.

Trains each variant (dp / f / v / fv) with the same preset and step budget on one clip store (the plans
are the store's ground-truth flows / future frames), then measures the masked action MSE (env units) of
DDIM-sampled chunks on held-out chunks for several step counts, with the time per chunk, and the
mean-action baseline. Prints one table and writes it, with the command, to
``benchmarks/results/policy.md``.

    python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate]   # once: LIBERO demos -> RUN/store
    python benchmarks/policy.py --store RUN --steps 400 --variants dp f fv
    python benchmarks/policy.py --synthetic --steps 300        # a write_synthetic_store instead of LIBERO

``--store`` is a clip store or a recipe run directory (its ``store/``). The variants train into ``--run-dir``
(default ``runs/bench_policy``, made if missing; a rerun resumes each variant's training).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import torch

from flip_rl.config import load_config
from flip_rl.io import write_text_atomic
from flip_rl.testing.benchmark_args import check_work_dir, resolve_store
from flip_rl.trainers.policy import evaluate, train


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--store", help="a clip store, or a recipe run directory RUN (uses RUN/store)")
    src.add_argument("--synthetic", action="store_true")
    p.add_argument("--variants", nargs="+", default=["dp", "f", "v", "fv"])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--ddim", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    p.add_argument("--eval-batches", type=int, default=8)
    p.add_argument(
        "--run-dir", default="runs/bench_policy", help="where the variants train (made if missing)"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="benchmarks/results/policy.md")
    p.add_argument("--preset", default="tiny")
    p.add_argument("overrides", nargs="*", default=[])
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]
    check_work_dir(p, args.run_dir)
    store = None if args.synthetic else str(resolve_store(p, args.store))
    overrides = list(args.overrides)
    if args.synthetic:
        from flip_rl.testing.stores import write_synthetic_store

        store = str(Path(args.run_dir) / "synthetic_store")
        if not Path(store, "store.json").exists():
            write_synthetic_store(
                store, views=2, image_size=64, grid=8, horizon=8, episodes_per_task=6, length=40
            )
        overrides.append("annotate.horizon=8")
    rows = []
    for variant in args.variants:
        cfg = load_config(
            args.preset,
            overrides
            + [
                f"policy.variant={variant}",
                f"policy.train.steps={args.steps}",
                f"policy.eval_batches={args.eval_batches}",
                f"policy.eval_steps_sweep=[{','.join(map(str, args.ddim))}]",
            ],
        )
        run = Path(args.run_dir) / variant
        t0 = time.perf_counter()
        summary = train(cfg, store, str(run))
        train_s = time.perf_counter() - t0
        res = evaluate(cfg, store, str(run / "ckpt"))
        rows.append((variant, summary, train_s, res))
        print(f"{variant}: trained {summary['steps']} steps in {train_s:.0f} s; mse {res['action_mse']:.4f}")

    head = "| variant | train s/step | mean-action MSE | " + " | ".join(f"MSE @{s} DDIM" for s in args.ddim)
    head += " | " + " | ".join(f"ms/chunk @{s}" for s in args.ddim) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(args.ddim))]
    for variant, summary, train_s, res in rows:
        by = res["by_steps"]
        mse = " | ".join(f"{by[str(s)]['action_mse']:.4f}" for s in args.ddim)
        ms = " | ".join(f"{1000 * by[str(s)]['seconds_per_chunk']:.1f}" for s in args.ddim)
        per_step = train_s / max(summary["steps_this_run"], 1)
        lines.append(f"| {variant} | {per_step:.2f} | {res['baseline_mean_action_mse']:.4f} | {mse} | {ms} |")
    table = "\n".join(lines)
    print(table)
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])])
    text = (
        f"# Policy benchmark ({dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC)\n\n`{command}`\n\n"
        f"store: {store}; {rows[0][3]['chunks'] if rows else 0} held-out chunks; "
        f"threads {args.threads}; MSE in env action units over labelled steps\n\n"
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, no GPU used; load average {load0:.1f} at "
        f"the start, {os.getloadavg()[0]:.1f} at the end.\n\n{table}\n"
    )
    write_text_atomic(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
