"""Planner speed: one planning step of the batched beam search vs the literal loop and vs the official
FLIP planner's sampler setting, with the share of time per module, candidates/s and peak memory.

    python benchmarks/planner.py [--ckpt-dir RUN] [--store STORE] [--out benchmarks/results/planner.md]

With ``--ckpt-dir`` holding trained action/, dynamics/ and value/ checkpoints, those are used; otherwise
real modules of the tiny preset's sizes, randomly initialised (timings are the same; quality is not).
PSNR of the video plans against the demo video per sampler setting needs a trained dynamics model and a
store (skipped with a note otherwise). The official planner samples each candidate by ancestral DDPM over
500 steps: on CPU that is run with ``--ddpm-cap`` steps and the dynamics time extrapolated linearly
(the per-step cost is constant), and said so in the output.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from flip_rl.config import FlipConfig, load_config
from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING, make_synthetic_sample
from flip_rl.planners.beam_search import PLAN_VIDEOS, BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env, random_world_model
from flip_rl.planners.loop_planner import LoopBeamSearchPlanner
from flip_rl.planners.world_model_env import FlipWorldModelEnv

MODULES = ("action", "dynamics", "value")


# -- measurement helpers ---------------------------------------------------------------------------------
def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    else:
        try:  # Linux: reset the peak resident set size (VmHWM) of this process
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            pass


def _peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def time_plan(planner: BeamSearchPlanner, start, repeats: int) -> dict:
    """Median wall time of ``repeats`` planning calls (after one warm-up) and the per-module split."""
    wm = planner.world_model
    dev = wm.device
    planner.reset_seed()
    planner(start.clone())  # warm-up (allocations, lazy init, compile)
    walls, mods = [], {m: [] for m in (*MODULES, "decode", "denoise")}
    _reset_peak(dev)
    for _ in range(repeats):
        wm.reset_timings()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        planner.reset_seed()  # every call draws the same noise: batched and loop plans are comparable
        t0 = time.perf_counter()
        out = planner(start.clone())
        if dev.type == "cuda":
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - t0)
        for m in mods:
            mods[m].append(wm.timings.get(m, 0.0))
    wall = statistics.median(walls)
    split = {m: statistics.median(v) for m, v in mods.items()}
    return {
        "wall": wall,
        "modules": split,
        "overhead": max(wall - sum(split[m] for m in MODULES), 0.0),
        "peak_mb": _peak_mb(dev),
        "plan": out,
    }


# -- the world model --------------------------------------------------------------------------------------
def build(args, cfg: FlipConfig) -> tuple[FlipWorldModelEnv, WorldShapes, str, object | None]:
    store = None
    if args.store and Path(args.store).exists():
        from flip_rl.data.store import ClipStore

        store = ClipStore.open(args.store, history=cfg.data.history)
    if args.ckpt_dir and all((Path(args.ckpt_dir) / m).exists() for m in MODULES):
        wm = load_world_model(args.ckpt_dir, cfg.planner, args.device)
        source = f"trained checkpoints from {args.ckpt_dir}"
        if store is None:
            raise SystemExit("--ckpt-dir needs --store (the data shapes come from it)")
        shapes = WorldShapes.from_store_meta(store.meta, cfg.data.history)
    else:
        if store is not None:
            shapes = WorldShapes.from_store_meta(store.meta, cfg.data.history)
        else:
            shapes = WorldShapes(
                history=cfg.data.history,
                views=len(cfg.env.views),
                image_size=cfg.env.image_size,
                horizon=cfg.annotate.horizon,
                num_points=cfg.annotate.grid**2,
                embedding_dim=384,
            )
        wm = random_world_model(shapes, cfg, seed=0).to(args.device)
        source = "randomly initialised real modules of the tiny preset's sizes (no trained checkpoints given)"
    return make_world_model_env(wm, shapes), shapes, source, store


def start_obs(env: FlipWorldModelEnv, shapes: WorldShapes, store) -> tuple:
    """A start observation (and the real frames after it, when a store gives a demo)."""
    if store is not None:
        from flip_rl.planners.long_horizon import episode_start

        eid = (store.episode_ids("val") or store.episode_ids())[0]
        rows = store.episode(eid)
        lang = store.language_table[int(rows.get("task_index")[0])]
        start = episode_start(rows, lang, shapes.history)
        return env.reset(start.to(env.device)), rows.get(("obs", "pixels"))[1:]
    s = make_synthetic_sample(
        1,
        history=shapes.history,
        horizon=shapes.horizon,
        views=shapes.views,
        image_size=shapes.image_size,
        grid=round(math.sqrt(shapes.num_points)),
        embedding_dim=shapes.embedding_dim,
    )
    return env.reset(s.select(HISTORY_PIXELS, LANGUAGE_EMBEDDING).to(env.device)), None


# -- the report -------------------------------------------------------------------------------------------
def fmt_split(r: dict) -> str:
    """action / dynamics (denoise + decode) / value / planner overhead, % of the wall time."""
    w, m = r["wall"], r["modules"]
    pct = lambda x: f"{100 * x / w:.0f}%"  # noqa: E731
    return (
        f"action {pct(m['action'])}, dynamics {pct(m['dynamics'])} (DiT {pct(m['denoise'])},"
        f" decode {pct(m['decode'])}), value {pct(m['value'])}, planner {pct(r['overhead'])}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt-dir", default=None)
    p.add_argument("--store", default="/work/data/store_tiny")
    p.add_argument("--sizes", nargs="+", default=["2x2", "4x4", "8x8"])
    p.add_argument("--ddim-steps", type=int, default=None, help="default: planner.num_inference_steps")
    p.add_argument("--ddim-sweep", type=int, nargs="+", default=[2, 5, 10, 25])
    p.add_argument("--ddpm-steps", type=int, default=500)
    p.add_argument(
        "--ddpm-cap", type=int, default=20, help="DDPM steps actually run on CPU (then extrapolated)"
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--levers", action="store_true", help="also time the speed levers (caching, lazy decode, ...)"
    )
    p.add_argument("--compile", action="store_true", help="with --levers: also time torch.compile of the DiT")
    p.add_argument("--out", default="benchmarks/results/planner.md")
    p.add_argument("--preset", default="tiny")
    p.add_argument("overrides", nargs="*", default=[])
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config(args.preset, list(args.overrides))
    if args.ddim_steps is not None:
        cfg.planner.num_inference_steps = args.ddim_steps
    env, shapes, source, store = build(args, cfg)
    wm = env.world_model
    start, real = start_obs(env, shapes, store)
    steps = cfg.planner.num_inference_steps
    lines = [
        "# Planner benchmark",
        "",
        "Command: `"
        + " ".join(["python", "benchmarks/planner.py", *(argv if argv is not None else sys.argv[1:])])
        + "`",
        "",
        f"- modules: {source}",
        f"- data shapes: {dataclasses.asdict(shapes)}",
        f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__},"
        f" {args.threads} thread(s), device {args.device}; load average {os.getloadavg()[0]:.1f} at start"
        " (the CPU is shared with other jobs: timings are medians of"
        f" {args.repeats} runs after one warm-up, and noisy)",
        f"- one planning step (H = 1), sampler DDIM {steps} steps (planner.num_inference_steps), gamma"
        f" {cfg.planner.gamma}",
        "",
        "## Batched vs literal loop (Algorithm 1 as written), one planning step",
        "",
        "| B×A | batched s | loop s | loop / batched | candidates/s (batched) | time split (batched) | peak MB batched / loop | same choices as the loop |",
        "|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    results = {}
    for size in args.sizes:
        b, a = (int(x) for x in size.lower().split("x"))
        kw = dict(beams=b, candidates=a, steps=1)
        batched = BeamSearchPlanner(env, cfg.planner, **kw)
        looped = LoopBeamSearchPlanner(env, cfg.planner, **kw)
        rb = time_plan(batched, start, args.repeats)
        rl = time_plan(looped, start, max(1, args.repeats - 1))
        same = all(
            torch.equal(x["choice"], y["choice"]) for x, y in zip(batched.trace, looped.trace, strict=True)
        )
        dv = max(
            float((x["reward"] - y["reward"]).abs().max())
            for x, y in zip(batched.trace, looped.trace, strict=True)
        )
        spread = float(batched.trace[0]["reward"].std())
        results[size] = rb
        row = (
            f"| {b}×{a} | {rb['wall']:.2f} | {rl['wall']:.2f} | {rl['wall'] / rb['wall']:.1f}× | "
            f"{b * a / rb['wall']:.1f} | {fmt_split(rb)} | {rb['peak_mb']:.0f} / {rl['peak_mb']:.0f} | {same}"
            f" (max value diff {dv:.1e}; value spread {spread:.1e}) |"
        )
        lines.append(row)
        print(row, flush=True)

    # -- the official FLIP planner's sampler: ancestral DDPM over 500 steps --------------------------------
    lines += [
        "",
        f"## vs the official FLIP planner's sampler (B×A batched, ancestral DDPM over {args.ddpm_steps} steps)",
        "",
    ]
    cap = min(args.ddpm_cap, args.ddpm_steps)
    extrapolated = cap < args.ddpm_steps
    if extrapolated:
        lines.append(
            f"DDPM run with {cap} steps; the DiT's measured time per denoising step is scaled to {args.ddpm_steps}"
            f" steps (t = t_run - t_DiT + t_DiT · {args.ddpm_steps}/{cap}; everything else is paid once per"
            " planning step): **extrapolated, not run** (too slow on this CPU)."
        )
    lines += ["", "| B×A | ours (DDIM) s | official (DDPM) s | official / ours |", "|---|---|---|---|"]
    print("\n".join(lines[-5:]), flush=True)
    old = wm.sampler, wm.num_inference_steps
    for size in args.sizes:
        b, a = (int(x) for x in size.lower().split("x"))
        wm.sampler, wm.num_inference_steps = "ddpm", cap
        r = time_plan(BeamSearchPlanner(env, cfg.planner, beams=b, candidates=a, steps=1), start, 1)
        wm.sampler, wm.num_inference_steps = old
        dit = r["modules"]["denoise"]
        total = r["wall"] - dit + dit * args.ddpm_steps / cap
        ours = results[size]["wall"]
        row = f"| {b}×{a} | {ours:.2f} | {total:.1f}{' (extrapolated)' if extrapolated else ''} | {total / ours:.0f}× |"
        lines.append(row)
        print(row, flush=True)

    # -- sampler settings: time and (with a trained model and a demo) PSNR of the plan ---------------------
    lines += ["", "## Sampler settings (B×A = 4×4, one planning step)", ""]
    trained = "trained" in source and real is not None
    if not trained:
        lines.append(
            "PSNR against the demo video: **skipped** — it needs a trained dynamics model and a store with demos"
            f" (modules: {source}; store {args.store}: {'found' if store is not None else 'not found'})."
            " Times below are real."
        )
    lines += [
        "",
        "| sampler | steps | s | candidates/s | PSNR of the plan vs demo (dB) |",
        "|---|---|---|---|---|",
    ]
    settings = [("ddim", s) for s in args.ddim_sweep] + [("ddpm", min(args.ddpm_cap, args.ddpm_steps))]
    for sampler, n in settings:
        wm.sampler, wm.num_inference_steps = sampler, n
        r = time_plan(BeamSearchPlanner(env, cfg.planner, beams=4, candidates=4, steps=1), start, 1)
        quality = "-"
        if trained:
            from flip_rl.metrics.video import psnr

            video = r["plan"].get(PLAN_VIDEOS)[0].flatten(0, 1).cpu()
            k = min(video.shape[0], real.shape[0])
            quality = f"{float(psnr(video[None, :k], real[None, :k])):.2f}"
        row = f"| {sampler} | {n} | {r['wall']:.2f} | {16 / r['wall']:.1f} | {quality} |"
        lines.append(row)
        print(row, flush=True)
    wm.sampler, wm.num_inference_steps = old

    if args.levers:
        lines += [
            "",
            f"## Speed levers (B×A = 4×4, one planning step, DDIM {steps})",
            "",
            "| setting | s | vs default |",
            "|---|---|---|",
        ]

        def run(**kw) -> float:
            pc = dataclasses.replace(cfg.planner, **kw)
            return time_plan(BeamSearchPlanner(env, pc, beams=4, candidates=4, steps=1), start, args.repeats)[
                "wall"
            ]

        base = run()
        lines.append(
            f"| default: history + language latents once per beam, lazy decoding | {base:.2f} | 1.0× |"
        )
        t = run(lazy_decode=False)
        lines.append(
            f"| decode every candidate's whole clip (lazy_decode=False) | {t:.2f} | {t / base:.2f}× |"
        )
        wm.cache_encodings = False
        t = run(lazy_decode=False)
        wm.cache_encodings = True
        lines.append(
            f"| ... and re-encode history / language for every candidate | {t:.2f} | {t / base:.2f}× |"
        )
        if args.device != "cpu":
            wm.amp_dtype = torch.bfloat16
            t = run()
            wm.amp_dtype = None
            lines.append(f"| bf16 autocast | {t:.2f} | {t / base:.2f}× |")
        else:
            lines.append(
                "| bf16 autocast | not timed: an option for GPUs (CPU bf16 matmuls are not faster here) | |"
            )
        if args.compile:
            from flip_rl.planners.world_model import _compile_inner

            _compile_inner(wm.dynamics)
            t0 = time.perf_counter()
            t = run()
            lines.append(
                f"| torch.compile of the DiT (first call incl. compile {time.perf_counter() - t0:.0f} s) | {t:.2f} |"
                f" {t / base:.2f}× |"
            )
        else:
            lines.append(
                "| torch.compile | not timed (pass --compile; compiling costs minutes on this CPU) | |"
            )
        print("\n".join(lines[-7:]), flush=True)

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
