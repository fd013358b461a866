"""Dynamics-module benchmark on the tiny preset: quality of flip / sc / noflow, and DDIM steps vs quality/time.

    python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate]   # once: LIBERO demos -> RUN/store
    nice python benchmarks/dynamics.py --store RUN --out benchmarks/results/dynamics.md
    nice python benchmarks/dynamics.py --store RUN --autoencoder RUN/autoencoder   # reuse a trained autoencoder
    nice python benchmarks/dynamics.py --synthetic dynamics.train.steps=5 autoencoder.train.steps=5   # no LIBERO

Trains the autoencoder, then the three variants with the preset's settings, on the store's training
episodes; evaluates all of them on the same held-out clips (``split="val"``) generated from their
history with the ground-truth flows: PSNR / SSIM in pixels and latent L2, next to the autoencoder's own
reconstruction of the ground truth (the ceiling any latent model can reach) and the copy-the-last-
history-frame baseline. Then, for ``flip``, generation time per clip and quality against the number of
DDIM steps. ``--store`` is a clip store or a recipe run directory (its ``store/``); ``--synthetic`` writes a
moving-square store (write_synthetic_store) instead. Everything trains into ``--run-dir`` (default
``runs/bench_dynamics``), which each run empties first: it must not be a recipe run directory.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import torch

from flip_rl.config import load_config
from flip_rl.testing.benchmark_args import check_work_dir, resolve_store
from flip_rl.trainers import autoencoder as ae_trainer
from flip_rl.trainers import dynamics as dyn_trainer


def fmt(x: float, nd: int = 2) -> str:
    return f"{x:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--store", help="a clip store, or a recipe run directory RUN (uses RUN/store)")
    src.add_argument("--synthetic", action="store_true", help="use write_synthetic_store instead of --store")
    p.add_argument(
        "--run-dir",
        default="runs/bench_dynamics",
        help="where everything trains (emptied first; made if missing)",
    )
    p.add_argument("--out", default="benchmarks/results/dynamics.md")
    p.add_argument(
        "--variants",
        nargs="+",
        default=["flip", "sc", "noflow"],
        help="rows: a variant, optionally with dynamics overrides of that row (flip@flow_warp=residual)",
    )
    p.add_argument("--ddim-steps", type=int, nargs="+", default=[5, 10, 25, 50])
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (1: 2 threads on a loaded 2-core box cost 5× the CPU)",
    )
    p.add_argument("overrides", nargs="*", default=[], help="config overrides of the tiny preset")
    p.add_argument(
        "--autoencoder", default=None, help="reuse this trained autoencoder run dir (skip its training)"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    load0 = os.getloadavg()[0]
    run = check_work_dir(p, args.run_dir)
    store_path = None if args.synthetic else resolve_store(p, args.store)
    if args.autoencoder and not (Path(args.autoencoder) / "ckpt").is_dir():
        p.error(
            f"--autoencoder {args.autoencoder}: no ckpt/ (expected a trained autoencoder run, e.g. RUN/autoencoder)"
        )
    cfg = load_config("tiny", args.overrides)
    shutil.rmtree(run, ignore_errors=True)
    if args.synthetic:
        from flip_rl.testing.stores import write_synthetic_store

        print("[bench] --synthetic: using write_synthetic_store", flush=True)
        store = write_synthetic_store(
            run / "store",
            tasks=2,
            episodes_per_task=4,
            length=40,
            image_size=cfg.env.image_size,
            views=len(cfg.env.views),
            grid=cfg.annotate.grid,
            horizon=cfg.annotate.horizon,
            history=cfg.data.history,
            future=cfg.annotate.horizon,
        )
        store_desc = (
            f"synthetic (write_synthetic_store: moving squares, 2 tasks × 4 episodes × 40-43 frames, "
            f"{cfg.env.image_size} px, {len(cfg.env.views)} views), not LIBERO"
        )
    else:
        store = ae_trainer.open_store(store_path, cfg)
        store_desc = f"`{store_path}`"
    meta = store.meta
    n_train, n_val = len(store.episode_ids("train")), len(store.episode_ids("val"))
    frames_train, frames_val = store.num_frames("train"), store.num_frames("val")
    print(f"[bench] store: {n_train} train / {n_val} val episodes, meta {json.dumps(meta)[:300]}", flush=True)

    # -- autoencoder ---------------------------------------------------------------------------------
    t0 = time.perf_counter()
    if args.autoencoder:  # reuse a trained autoencoder checkpoint (copied into the run dir)
        shutil.copytree(args.autoencoder, run / "autoencoder")
        ae_eval = ae_trainer.evaluate(cfg, store, run / "autoencoder")
        ae_sum, ae_seconds = {"val_psnr": ae_eval["psnr"]}, float("nan")
        ae_note = f"reused from `{args.autoencoder}` (its training time is not part of this run)"
    else:
        ae_sum = ae_trainer.train(cfg, store, run / "autoencoder", progress=False)
        ae_seconds = time.perf_counter() - t0
        ae_note = f"{ae_seconds:.0f} s"
    print(f"[bench] autoencoder: {ae_note}, val PSNR {ae_sum['val_psnr']:.2f} dB", flush=True)

    # -- variants ------------------------------------------------------------------------------------
    trained = {}
    for variant in args.variants:
        # "flip" or "flip@residual=false,lr=..": the variant plus dynamics.* overrides of this row only
        name, _, extra = variant.partition("@")
        vcfg = load_config(
            "tiny",
            args.overrides
            + [f"dynamics.variant={name}", f"dynamics.autoencoder_ckpt={run / 'autoencoder'}"]
            + [f"dynamics.{kv}" for kv in extra.split(",") if kv],
        )
        t0 = time.perf_counter()
        s = dyn_trainer.train(vcfg, store, run / f"dynamics_{variant}", progress=False)
        trained[variant] = {
            "seconds": time.perf_counter() - t0,
            "first": s["first_loss"],
            "last": s["last_loss"],
        }
        print(
            f"[bench] {variant}: {trained[variant]['seconds']:.0f} s, loss {s['first_loss']:.3f} → {s['last_loss']:.3f}",
            flush=True,
        )

    # -- evaluation on the same held-out clips ------------------------------------------------------
    steps0 = cfg.dynamics.num_inference_steps
    batch = store.sample(
        cfg.dynamics.eval_clips, split="val", generator=torch.Generator().manual_seed(cfg.seed + 1)
    )
    quality = {}
    modules = {}
    for variant in args.variants:
        modules[variant] = dyn_trainer.load_dynamics_module(run / f"dynamics_{variant}")
        res = dyn_trainer.generate_and_score(
            modules[variant], batch, steps0, seed=cfg.seed, chunk=cfg.dynamics.eval_batch
        )
        quality[variant] = res
        if variant == args.variants[0]:
            dyn_trainer.write_samples(
                Path(args.out).parent / "dynamics_samples", res["history"], res["pred"], res["target"]
            )
        print(
            f"[bench] eval {variant}: PSNR {res['psnr_mean']:.2f} SSIM {res['ssim_mean']:.3f} L2 {res['latent_l2_mean']:.3f}",
            flush=True,
        )

    # -- DDIM steps vs quality and time (flip) -------------------------------------------------------
    sweep_variant = "flip" if "flip" in modules else args.variants[0]
    d = load_config("tiny", args.overrides).dynamics
    sweep = []
    for steps in args.ddim_steps:
        res = dyn_trainer.generate_and_score(
            modules[sweep_variant], batch, steps, seed=cfg.seed, chunk=cfg.dynamics.eval_batch
        )
        sweep.append((steps, res))
        print(
            f"[bench] {sweep_variant} {steps} steps: {res['seconds_per_clip']:.3f} s/clip, PSNR {res['psnr_mean']:.2f}",
            flush=True,
        )

    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    a = cfg.autoencoder
    ref = quality[args.variants[0]]
    lines = [
        "# Dynamics module benchmark (tiny preset, CPU)",
        "",
        f"Command: `nice python benchmarks/dynamics.py {' '.join(sys.argv[1:])}`  ",
        f"Run {dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} on {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPU cores, no GPU used, load average {load0:.1f} at the start and "
        f"{os.getloadavg()[0]:.1f} at the end, torch {torch.__version__}, {args.threads} threads; "
        f"benchmark total {wall / 60:.1f} min wall, {cpu / 60:.1f} min CPU of this process.",
        "",
        f"Store: {store_desc}: {n_train} train episodes ({frames_train} frames), {n_val} held-out episodes "
        f"({frames_val} frames); {meta.get('image_size')} px, views {meta.get('views')}, grid {meta.get('grid')}, "
        f"flow horizon L = {meta.get('horizon')}, history h = {cfg.data.history}.",
        "",
        f"Autoencoder: AutoencoderKL {a.block_out_channels} (latents {tuple(modules[args.variants[0]].generator.latent_shape)}), "
        f"{a.train.steps} steps × {a.train.batch_size} frames, lr {a.train.lr}: {ae_note}; held-out "
        f"reconstruction PSNR {ae_sum['val_psnr']:.2f} dB. DiT: d = {d.hidden}, {d.depth} blocks (spatial/temporal "
        f"alternating), {d.heads} heads, patch {d.patch_size}, {d.prediction_type}, {d.num_train_timesteps} train "
        f"timesteps ({d.beta_schedule}), {d.train.steps} steps × batch {d.train.batch_size} (× views), lr {d.train.lr}, "
        f"EMA {d.train.ema_decay}, condition dropout {d.cond_drop_prob}, residual {d.residual}, flow_warp {d.flow_warp} "
        "(rows with `@key=value` override those for that row).",
        "",
        f"## Quality on {batch.batch_size[0]} held-out clips (ground-truth flows, DDIM {steps0} steps, guidance 1)",
        "",
        "PSNR (dB) and SSIM over all L generated frames of both views, per clip then averaged; latent L2 = mean "
        "squared difference of the unit-variance latents. No FVD (no I3D weights here).",
        "",
        "| model | PSNR ↑ | SSIM ↑ | latent L2 ↓ | train time (s) | loss first → last |",
        "|---|---|---|---|---|---|",
    ]
    for variant in args.variants:
        q, t = quality[variant], trained[variant]
        lines.append(
            f"| {variant} | {fmt(q['psnr_mean'])} | {fmt(q['ssim_mean'], 3)} | {fmt(q['latent_l2_mean'], 3)} | "
            f"{t['seconds']:.0f} | {t['first']:.3f} → {t['last']:.3f} |"
        )
    lines += [
        f"| copy last history frame (baseline) | {fmt(ref['copy_psnr_mean'])} | {fmt(ref['copy_ssim_mean'], 3)} | "
        f"{fmt(ref['copy_latent_l2_mean'], 3)} | – | – |",
        f"| autoencoder reconstruction of the truth (ceiling) | {fmt(ref['ae_psnr_mean'])} | {fmt(ref['ae_ssim_mean'], 3)} | 0 | – | – |",
        "",
        f"## DDIM steps vs quality and time ({sweep_variant}, same clips, batches of {cfg.dynamics.eval_batch} clips)",
        "",
        "Time per clip = time of batched generation (history encoding, all DDIM steps, decoding L×V frames) / clips; "
        "wall time depends on the other jobs on the machine, CPU time (this process, 1 thread) less so.",
        "",
        "| DDIM steps | CPU s / clip | wall s / clip | PSNR ↑ | SSIM ↑ | latent L2 ↓ |",
        "|---|---|---|---|---|---|",
    ]
    for steps, res in sweep:
        lines.append(
            f"| {steps} | {fmt(res['cpu_seconds_per_clip'], 3)} | {fmt(res['seconds_per_clip'], 3)} | {fmt(res['psnr_mean'])} | {fmt(res['ssim_mean'], 3)} | "
            f"{fmt(res['latent_l2_mean'], 3)} |"
        )
    lines += [
        "",
        "Samples (history | generated | ground truth, per clip and view): `benchmarks/results/dynamics_samples/samples.png`.",
        "",
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
