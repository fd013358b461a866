"""Benchmark of flow annotation and the clip store.

Prints, and writes with the command to ``benchmarks/results/annotate.md``:
- annotation throughput (frames/s) of each tracker on LIBERO demos (sim: replay + depth/segmentation/RGB
  render of both views + tracking; opencv: DIS on the same frames; cotracker only with --cotracker-path),
- ADE (px) of the OpenCV tracker against the exact sim tracker on the same frames (points the sim tracker
  calls visible, steps 1..L-1; all points and moving ones) and how often they agree on visibility,
- storage bytes per frame (tiny and paper shapes; on disk for a real store),
- clip-sampling throughput (``ClipStore.sample``, clips/s at batch 32) for the tiny and the paper shapes
  (paper: 128 px, 2 views, 529 points, L = 16, history 16, future 16, on a synthetic store of that shape),
- the on-paper disk size of a paper-shape store of 50 demos × 10 tasks.

    python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate]   # once: RUN/demos and RUN/store
    python benchmarks/annotate.py --demos RUN              # RUN/demos, and RUN/store for the on-disk rows
    python benchmarks/annotate.py --demos DEMOS --store STORE --max-frames 30

``--demos`` is a folder of LIBERO HDF5 demos (``flip-rl collect --out DEMOS``) or a recipe run directory
(its ``demos/``; then ``--store`` defaults to its ``store/``). ``--store`` is optional: without it the
on-disk and real-store sampling rows are left out. The synthetic stores go to a temporary folder.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from flip_rl.annotate.grid import query_grid
from flip_rl.annotate.opencv_tracker import OpenCVTracker
from flip_rl.annotate.sim_tracker import SimTracker, track_scene
from flip_rl.config import AnnotateConfig
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE, SIM_STATE
from flip_rl.data.store import ClipStore, _row_spec
from flip_rl.io import write_text_atomic
from flip_rl.testing.stores import write_synthetic_store

TINY = {"image_size": 64, "views": 2, "grid": 8, "horizon": 8, "history": 2}
PAPER = {"image_size": 128, "views": 2, "grid": 23, "horizon": 16, "history": 16}


def row_bytes(shape: dict) -> int:
    meta = {
        "views": ["v"] * shape["views"],
        "image_size": shape["image_size"],
        "grid": shape["grid"],
        "horizon": shape["horizon"],
        "proprio_dim": 15,
    }
    total = 0
    for shp, dtype in _row_spec(meta).values():
        total += int(np.prod(shp, dtype=np.int64)) * torch.empty(0, dtype=dtype).element_size()
    return total


def du_bytes(path: Path) -> int:
    return sum(os.stat(p).st_blocks * 512 for p in path.rglob("*") if p.is_file())


def bench_trackers(demos: Path, episodes: int, max_frames: int, cfg: AnnotateConfig, cotracker: str | None):
    from flip_rl.annotate.pipeline import hdf5_files
    from flip_rl.data.hdf5 import load_episodes, validate_libero_hdf5
    from flip_rl.envs.replay import StateRenderer

    files = hdf5_files([demos])  # the demos, not collect's failures/
    if not files:
        raise SystemExit(f"no .hdf5 demos under {demos}")
    rows_out = {"sim": [0, 0.0], "opencv": [0, 0.0]}
    track_seconds = 0.0
    if cotracker:
        rows_out["cotracker"] = [0, 0.0]
    errs, errs_moving, agree, n_eps = [], [], [], 0
    paper_ms = []
    for f in files:
        summary = validate_libero_hdf5(f)
        renderer = StateRenderer.from_env_args(
            summary.bddl_file_name, summary.env_args, depth=True, segmentation=True, antialias=False
        )
        sim = SimTracker(
            renderer, depth_tolerance=cfg.depth_tolerance, depth_tolerance_rel=cfg.depth_tolerance_rel
        )
        cv = OpenCVTracker(
            preset=cfg.opencv_preset,
            finest_scale=cfg.opencv_finest_scale,
            abs_threshold=cfg.fb_abs_threshold,
            rel_threshold=cfg.fb_rel_threshold,
        )
        for _meta, rows in load_episodes(f, max_episodes=episodes):
            states = rows.get(SIM_STATE).numpy()[:max_frames]
            t_len = states.shape[0]
            t0 = time.perf_counter()
            gt = sim.track(None, grid=cfg.grid, horizon=cfg.horizon, states=states)
            dt_sim = time.perf_counter() - t0
            rec = sim.last_record
            t0 = time.perf_counter()
            track_scene(rec, query_grid(cfg.grid, rec.depth.shape[-1]).numpy(), cfg.horizon)
            dt_track = time.perf_counter() - t0
            t0 = time.perf_counter()
            track_scene(rec, query_grid(23, rec.depth.shape[-1]).numpy(), 16)
            paper_ms.append((time.perf_counter() - t0) * 1000 / t_len / rec.depth.shape[1])
            rows_out["sim"][0] += t_len
            rows_out["sim"][1] += dt_sim
            track_seconds += dt_track
            frames = torch.from_numpy(np.ascontiguousarray(rec.rgb.transpose(0, 1, 4, 2, 3)))
            t0 = time.perf_counter()
            est = cv.track(frames, grid=cfg.grid, horizon=cfg.horizon)
            rows_out["opencv"][0] += t_len
            rows_out["opencv"][1] += time.perf_counter() - t0
            if cotracker:
                from flip_rl.annotate.cotracker import CoTrackerAdapter

                t0 = time.perf_counter()
                CoTrackerAdapter(cotracker).track(frames, grid=cfg.grid, horizon=cfg.horizon)
                rows_out["cotracker"][0] += t_len
                rows_out["cotracker"][1] += time.perf_counter() - t0
            gp, gv = gt[FLOW_POINTS][:, :, 1:], gt[FLOW_VISIBLE][:, :, 1:]
            ep, ev = est[FLOW_POINTS][:, :, 1:], est[FLOW_VISIBLE][:, :, 1:]
            step = (gt[FLOW_POINTS][:, :, 1:] - gt[FLOW_POINTS][:, :, :-1]).norm(dim=-1)
            e = (gp - ep).norm(dim=-1)
            errs.append(e[gv])
            errs_moving.append(e[gv & (step >= 1.0)])
            agree.append((gv == ev).float().flatten())
            n_eps += 1
        renderer.close()
    fps = {k: v[0] / v[1] for k, v in rows_out.items() if v[1] > 0}
    ade = {
        "all": float(torch.cat(errs).mean()),
        "moving": float(torch.cat(errs_moving).mean()) if torch.cat(errs_moving).numel() else float("nan"),
        "median_all": float(torch.cat(errs).median()),
        "vis_agree": float(torch.cat(agree).mean()),
        "episodes": n_eps,
        "frames": rows_out["sim"][0],
        "paper_track_ms": float(np.mean(paper_ms)),
        "track_ms": track_seconds * 1000 / max(rows_out["sim"][0], 1),
    }
    return fps, ade


def bench_sampling(store: ClipStore, batches: int, batch: int = 32) -> float:
    g = torch.Generator().manual_seed(0)
    store.sample(batch, split=None, generator=g)  # warm-up
    t0 = time.perf_counter()
    for _ in range(batches):
        store.sample(batch, split=None, generator=g)
    return batches * batch / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--demos",
        required=True,
        help="folder of LIBERO HDF5 demos, or a recipe run directory RUN (RUN/demos)",
    )
    p.add_argument(
        "--store", default=None, help="a clip store (optional; default RUN/store with --demos RUN)"
    )
    p.add_argument("--episodes", type=int, default=1, help="demos per file for tracker timing/ADE")
    p.add_argument("--max-frames", type=int, default=120, help="frames per demo for tracker timing/ADE")
    p.add_argument(
        "--paper-episodes", type=int, default=8, help="episodes of the synthetic paper-shape store"
    )
    p.add_argument("--paper-length", type=int, default=100, help="their length")
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--assumed-length", type=int, default=300, help="episode length for the on-paper size")
    p.add_argument("--cotracker-path", default=None)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "annotate.md"))
    args = p.parse_args(argv)
    demos = Path(args.demos)
    if (demos / "demos").is_dir() and not any(demos.glob("*.hdf5")):  # a recipe run directory
        if args.store is None and (demos / "store" / "store.json").exists():
            args.store = str(demos / "store")
        demos = demos / "demos"
    if not demos.is_dir() or not any(demos.glob("*.hdf5")):
        p.error(
            f"--demos {args.demos}: no .hdf5 demos there; make them with `python recipes/flip_libero.py "
            "run_dir=RUN stages=[collect]` (then --demos RUN) or `flip-rl collect ... --out DEMOS`"
        )
    if args.store is not None and not (Path(args.store) / "store.json").exists():
        p.error(f"--store {args.store}: not a clip store (no store.json)")
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    cfg = AnnotateConfig()
    lines = [f"# Annotation benchmark ({dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC)", ""]
    lines += [
        "```",
        "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
        "```",
        "",
    ]
    lines += [
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, no GPU used, torch threads 1; load average "
        f"{load0:.1f} at the start (the end's is the last line); other jobs make the timings noisy.",
        "",
    ]

    fps, ade = bench_trackers(demos, args.episodes, args.max_frames, cfg, args.cotracker_path)
    lines += [
        f"## Trackers ({ade['episodes']} demos, {ade['frames']} frames, {TINY['image_size']} px, 2 views, "
        f"{cfg.grid}×{cfg.grid} points, L = {cfg.horizon})",
        "",
        "| tracker | frames/s |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.2f} |" for k, v in fps.items()]
    if "cotracker" not in fps:
        lines += ["| cotracker | not measured (no local weights) |"]
    lines += [
        "",
        "sim = replay + depth/segmentation/RGB render of both views + tracking; the tracking arithmetic alone "
        f"costs {ade['track_ms']:.2f} ms/frame (both views) here, and "
        f"{ade['paper_track_ms']:.2f} ms per frame per view at the paper's 529 points × 16 steps.",
        "",
        "ADE of the OpenCV tracker against the exact sim tracker (same frames; points the sim tracker calls "
        "visible; steps 1..L-1):",
        "",
        "| ADE all (px) | median (px) | ADE moving, step >= 1 px (px) | visibility agreement |",
        "|---|---|---|---|",
        f"| {ade['all']:.3f} | {ade['median_all']:.3f} | {ade['moving']:.3f} | {ade['vis_agree']:.3f} |",
        "",
    ]
    tiny_b, paper_b = row_bytes(TINY), row_bytes(PAPER)
    lines += ["## Storage", "", "| shape | bytes per frame (row) |", "|---|---|"]
    lines += [f"| tiny (64 px, 2 views, 64 points, L 8) | {tiny_b:,} |"]
    lines += [f"| paper (128 px, 2 views, 529 points, L 16) | {paper_b:,} |"]
    real = Path(args.store) if args.store else None
    has_real = real is not None
    if has_real:
        st = ClipStore.open(real)
        disk = du_bytes(real)
        lines += [f"| {real} on disk ({len(st)} frames) | {disk / max(len(st), 1):,.0f} (du / frames) |"]
    n_frames = 50 * 10 * args.assumed_length
    if has_real:
        lines += ["", f"Mean episode length of {real}: {len(st) / max(len(st.episodes), 1):.0f} steps."]
    lines += [
        "",
        f"Paper-shape store for 50 demos × 10 tasks at an assumed {args.assumed_length} steps per demo "
        f"({n_frames:,} frames): {n_frames * paper_b / 1e9:.1f} GB of rows (+ simulator states, "
        f"{n_frames * 8 * 123 / 1e9:.2f} GB at ~123 float64 per step).",
        "",
    ]

    lines += ["## Clip sampling (ClipStore.sample, batch 32)", "", "| store | clips/s |", "|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        tiny = write_synthetic_store(
            Path(tmp) / "tiny",
            tasks=2,
            episodes_per_task=6,
            length=60,
            image_size=64,
            views=2,
            grid=8,
            horizon=8,
            history=2,
        )
        lines += [f"| synthetic tiny shape (h 2, F 8) | {bench_sampling(tiny, args.batches):.0f} |"]
        if has_real:
            lines += [
                f"| {real} (h 2, F 8) | {bench_sampling(ClipStore.open(real, history=2), args.batches):.0f} |"
            ]
        t0 = time.perf_counter()
        paper = write_synthetic_store(
            Path(tmp) / "paper",
            tasks=2,
            episodes_per_task=args.paper_episodes // 2,
            length=args.paper_length,
            image_size=128,
            views=2,
            grid=23,
            horizon=16,
            history=16,
            future=16,
        )
        build = time.perf_counter() - t0
        lines += [
            f"| synthetic paper shape (h 16, F 16; {len(paper)} frames, {du_bytes(paper.path) / 1e6:.0f} MB, "
            f"built in {build:.0f} s) | {bench_sampling(paper, max(2, args.batches // 2)):.1f} |"
        ]
        open_t0 = time.perf_counter()
        ClipStore.open(paper.path, history=16).sample(1, split=None)
        lines += [
            "",
            f"Reopening the paper-shape store and sampling once: {time.perf_counter() - open_t0:.3f} s.",
        ]
    lines += [
        "",
        "The synthetic stores were just written, so their pages are in the OS cache: these are memory-speed "
        "figures; a store larger than RAM samples at disk speed.",
    ]
    lines += ["", f"Load average at the end: {os.getloadavg()[0]:.1f}."]
    text = "\n".join(lines) + "\n"
    print(text)
    write_text_atomic(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
