"""Planner speed: one planning step, batched vs literal loop and our sampler vs the official FLIP setting.

    python benchmarks/planner.py                                  # random tiny-preset modules, CPU
    python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate,train_autoencoder,train_action,train_dynamics,train_value]
    python benchmarks/planner.py --run-dir RUN --out benchmarks/results/planner.json   # RUN's modules and RUN/store

Every timed row is the median and min-max (and IQR) of ``--repeats`` calls after ``--warmup`` untimed
ones, all in this one process; the rows of one B×A are timed interleaved, repeat by repeat, with the same
seeds. Rows: the batched planner and the literal loop (Algorithm 1 as written) with our sampler setting
(``planner.sampler`` / ``planner.num_inference_steps``), the batched planner with ``--sampler`` /
``--steps`` (default ancestral DDPM over 500 steps, the official FLIP planner's), one call of each
world-model module (its FLOPs counted with ``FlopCounterMode``, FLOP/s as a fraction of a large fp32
matmul's, timed here) and the matmul itself. Each planning row gives the VAE decode's and the DiT's share
of its time. With ``--store`` the plans start from a demo's first frame and get their PSNR against its
real future frames; modules come from ``--run-dir RUN/{action,dynamics,value}`` (a recipe run directory;
``--store`` then defaults to ``RUN/store``) or are the tiny preset's, randomly initialised (then timings hold
and PSNR is meaningless).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from flip_rl.config import FlipConfig, load_config
from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.data.spec import DataSpec
from flip_rl.planners.beam_search import PLAN_VIDEOS, BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env
from flip_rl.planners.loop_planner import LoopBeamSearchPlanner
from flip_rl.planners.world_model import FlipWorldModel, generators_from_seeds
from flip_rl.planners.world_model_env import QUERY_POINTS, FlipWorldModelEnv
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.testing.world_models import random_world_model

MODULES = ("action", "dynamics", "value")
COLUMNS = (
    "row",
    "B×A",
    "sampler",
    "median s",
    "min-max s",
    "IQR s",
    "candidates/s",
    "batched/loop",
    "vs ours",
    "decode %",
    "DiT %",
    "PSNR dB",
    "GFLOP",
    "GFLOP/s",
    "of peak",
)


# -- measurement --------------------------------------------------------------------------------------
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class DecodeTimer:
    """Times the VAE decode from outside: wraps the autoencoder's ``decode_frames`` on the instance."""

    def __init__(self, wm: FlipWorldModel) -> None:
        self.seconds = 0.0
        self.ae = getattr(wm.dynamics, "autoencoder", None)
        self.device = wm.device
        inner = getattr(self.ae, "decode_frames", None)
        if not callable(inner):
            self.ae = None
            return

        def timed(*args, **kwargs):
            _sync(self.device)
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            _sync(self.device)
            self.seconds += time.perf_counter() - t0
            return out

        self.ae.decode_frames = timed

    def close(self) -> None:
        if self.ae is not None:
            del self.ae.decode_frames


def stats(times: list[float]) -> dict[str, float]:
    """Median, min, max and interquartile range of a list of seconds."""
    q = statistics.quantiles(times, n=4, method="inclusive") if len(times) > 1 else [times[0]] * 3
    return {"median": statistics.median(times), "min": min(times), "max": max(times), "iqr": q[2] - q[0]}


def time_interleaved(
    fns: dict[str, Callable[[], Any]], wm: FlipWorldModel, decode: DecodeTimer, warmup: int, repeats: int
) -> dict[str, dict[str, Any]]:
    """Warm up each function, then time them in turn ``repeats`` times: walls, decode and DiT seconds."""
    dev = wm.device
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    rec = {k: {"walls": [], "decode": [], "denoise": [], "out": None} for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            wm.reset_timings()
            decode.seconds = 0.0
            _sync(dev)
            t0 = time.perf_counter()
            out = fn()
            _sync(dev)
            r = rec[name]
            r["walls"].append(time.perf_counter() - t0)
            r["decode"].append(decode.seconds)
            r["denoise"].append(wm.timings.get("denoise", 0.0))
            r["out"] = out
    return rec


def time_call(fn: Callable[[], Any], device: torch.device, warmup: int, repeats: int) -> list[float]:
    """Seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    walls = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        walls.append(time.perf_counter() - t0)
    return walls


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn`` (matmuls, convolutions and attention, as FlopCounterMode counts them)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def matmul_peak(size: int, device: torch.device, warmup: int, repeats: int) -> tuple[list[float], int]:
    """Seconds of a size×size fp32 matmul and its FLOPs (2·size³)."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    return time_call(lambda: a @ b, device, max(warmup, 1), repeats), 2 * size**3


# -- the world model ------------------------------------------------------------------------------------
def build(args: argparse.Namespace, cfg: FlipConfig) -> tuple[FlipWorldModelEnv, WorldShapes, str, Any]:
    """The env over the world model (from ``--run-dir`` or random tiny modules) and the store, if any."""
    store = None
    if args.store:
        from flip_rl.data.store import ClipStore

        store = ClipStore.open(args.store, history=cfg.data.history)
    if args.run_dir:
        wm = load_world_model(args.run_dir, cfg.planner, args.device)
        source = f"trained checkpoints from {args.run_dir}"
    else:
        wm = None
        source = f"randomly initialised modules of the {args.preset} preset (timings hold, PSNR does not)"
    if store is not None:
        shapes = WorldShapes.from_spec(DataSpec.from_store(store, history=cfg.data.history))
    else:
        shapes = WorldShapes(
            history=cfg.data.history,
            views=len(cfg.env.views),
            image_size=cfg.env.image_size,
            horizon=cfg.annotate.horizon,
            num_points=cfg.annotate.grid**2,
            embedding_dim=384,
        )
    if wm is None:
        wm = random_world_model(shapes, cfg, seed=0).to(args.device)
    return make_world_model_env(wm, shapes), shapes, source, store


def start_obs(env: FlipWorldModelEnv, shapes: WorldShapes, store: Any) -> tuple[Any, torch.Tensor | None]:
    """A start observation, and the real frames after it (T×V×3×H×W) when a store gives a demo."""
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


@contextlib.contextmanager
def sampling(wm: FlipWorldModel, sampler: str, steps: int) -> Iterator[None]:
    """The world model's sampler and step count set inside the block."""
    old = wm.sampler, wm.num_inference_steps
    wm.sampler, wm.num_inference_steps = sampler, steps
    try:
        yield
    finally:
        wm.sampler, wm.num_inference_steps = old


def plan_fn(planner: BeamSearchPlanner, start: Any, sampler: str, steps: int) -> Callable[[], Any]:
    """One planning call from ``start`` with the same seeds every time."""

    def fn():
        planner.reset_seed()
        with sampling(planner.world_model, sampler, steps):
            return planner(start.clone())

    return fn


def plan_psnr(plan: Any, real: torch.Tensor | None) -> float | None:
    """PSNR (dB) of a plan's video against the demo's real frames after the start."""
    if real is None:
        return None
    from flip_rl.metrics.video import psnr

    video = plan.get(PLAN_VIDEOS)[0].flatten(0, 1).cpu()  # (H·L)×V×3×S×S
    k = min(video.shape[0], real.shape[0])
    return float(psnr(video[None, :k], real[None, :k])[0])


def module_calls(
    env: FlipWorldModelEnv, start: Any, beams: int, cands: int
) -> dict[str, tuple[Callable[[], Any], int]]:
    """One call of each world-model module at B beams × A candidates (the planner's inputs), by name."""
    wm = env.world_model
    obs = start.expand(beams).clone()
    history, query, language = obs.get(HISTORY_PIXELS), obs.get(QUERY_POINTS), obs.get(LANGUAGE_EMBEDDING)
    rows = beams * cands
    index = torch.arange(beams, device=wm.device).repeat_interleave(cands)
    seeds = torch.arange(rows)

    def gens() -> list[torch.Generator]:
        return generators_from_seeds(seeds, wm.device)

    flat = wm.propose(history, query, language, cands, gens()).flatten(0, 1)
    calls: dict[str, tuple[Callable[[], Any], int]] = {
        "action": (lambda: wm.propose(history, query, language, cands, gens()), rows)
    }
    if wm.has_latents:
        latents = wm.imagine_latents(history, flat, language, gens(), index)
        calls["dynamics (DiT sampling)"] = (
            lambda: wm.imagine_latents(history, flat, language, gens(), index),
            rows,
        )
        calls["VAE decode (whole clips)"] = (lambda: wm.decode(latents), rows)
        clip = wm.decode(latents)
    else:
        calls["dynamics"] = (lambda: wm.imagine(history, flat, language, gens(), index), rows)
        clip = wm.imagine(history, flat, language, gens(), index)
    calls["value"] = (lambda: wm.score(clip, language, index), rows)
    return calls


# -- the report -----------------------------------------------------------------------------------------
def _size(text: str) -> tuple[int, int]:
    b, a = (int(x) for x in text.lower().split("x"))
    return b, a


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def row_cells(r: dict[str, Any]) -> list[str]:
    """The table cells of one row."""
    s = r["stats"]
    return [
        r["row"],
        r.get("size", "-"),
        r.get("sampler", "-"),
        f"{s['median']:.4g}",
        f"{s['min']:.4g}-{s['max']:.4g}",
        f"{s['iqr']:.2g}",
        _fmt(r.get("candidates_per_s"), ".3g"),
        r.get("ratio_text", "-"),
        r.get("vs_ours_text", "-"),
        _fmt(r.get("decode_share") and 100 * r["decode_share"], ".0f"),
        _fmt(r.get("denoise_share") and 100 * r["denoise_share"], ".0f"),
        _fmt(r.get("psnr"), ".2f"),
        _fmt(r.get("flops") and r["flops"] / 1e9, ".3g"),
        _fmt(r.get("flop_per_s") and r["flop_per_s"] / 1e9, ".3g"),
        _fmt(r.get("of_peak"), ".1%"),
    ]


def emit(r: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    """Keep a row and print it as one line."""
    rows.append(r)
    print("  ".join(f"{k}={v}" for k, v in zip(COLUMNS, row_cells(r), strict=True) if v != "-"), flush=True)


def planning_rows(
    args: argparse.Namespace, cfg: FlipConfig, env: FlipWorldModelEnv, start: Any, real: torch.Tensor | None
) -> list[dict[str, Any]]:
    """Batched / loop / official-sampler rows, each B×A timed interleaved."""
    wm = env.world_model
    ours = (cfg.planner.sampler, cfg.planner.num_inference_steps)
    official = (args.sampler, args.steps)
    decode = DecodeTimer(wm)
    rows: list[dict[str, Any]] = []
    try:
        sizes = list(dict.fromkeys([*args.sizes, *args.official_sizes]))
        for size in sizes:
            b, a = _size(size)
            kw = dict(beams=b, candidates=a, steps=1)
            batched = BeamSearchPlanner(env, cfg.planner, **kw)
            fns = {"batched": plan_fn(batched, start, *ours)}
            if size in args.sizes:
                looped = LoopBeamSearchPlanner(env, cfg.planner, **kw)
                fns["loop"] = plan_fn(looped, start, *ours)
            if size in args.official_sizes:
                fns["official"] = plan_fn(BeamSearchPlanner(env, cfg.planner, **kw), start, *official)
            rec = time_interleaved(fns, wm, decode, args.warmup, args.repeats)
            for name, r in rec.items():
                sampler, steps = official if name == "official" else ours
                walls = r["walls"]
                row = {
                    "row": f"{name} planner" if name != "official" else "batched planner (compared sampler)",
                    "size": f"{b}×{a}",
                    "sampler": f"{sampler} {steps}",
                    "walls": walls,
                    "stats": stats(walls),
                    "candidates_per_s": b * a / statistics.median(walls),
                    "decode_share": statistics.median(d / w for d, w in zip(r["decode"], walls, strict=True)),
                    "denoise_share": statistics.median(
                        d / w for d, w in zip(r["denoise"], walls, strict=True)
                    ),
                    "psnr": plan_psnr(r["out"], real),
                }
                if name == "batched" and "loop" in rec:
                    lw = rec["loop"]["walls"]
                    paired = [x / y for x, y in zip(walls, lw, strict=True)]
                    row["ratio"] = statistics.median(walls) / statistics.median(lw)
                    same = all(
                        torch.equal(x["choice"].cpu(), y["choice"].cpu())
                        for x, y in zip(batched.trace, looped.trace, strict=True)
                    )
                    row["same_choices_as_loop"] = same
                    row["ratio_text"] = (
                        f"{row['ratio']:.2f} ({min(paired):.2f}-{max(paired):.2f})"
                        f"{'' if same else ', picks differ'}"
                    )
                if name == "official":
                    row["vs_ours"] = statistics.median(walls) / statistics.median(rec["batched"]["walls"])
                    row["vs_ours_text"] = f"{row['vs_ours']:.1f}×"
                emit(row, rows)
    finally:
        decode.close()
    return rows


def flop_rows(
    args: argparse.Namespace, cfg: FlipConfig, env: FlipWorldModelEnv, start: Any
) -> list[dict[str, Any]]:
    """The matmul peak, then one call of each module: FLOPs, FLOP/s and the fraction of the peak."""
    wm, dev = env.world_model, env.world_model.device
    rows: list[dict[str, Any]] = []
    walls, flops = matmul_peak(args.matmul_size, dev, args.warmup, args.repeats)
    peak = flops / min(walls)
    emit(
        {
            "row": f"fp32 matmul {args.matmul_size}² (peak: best repeat)",
            "walls": walls,
            "stats": stats(walls),
            "flops": flops,
            "flop_per_s": peak,
            "of_peak": 1.0,
        },
        rows,
    )
    b, a = _size(args.flop_size)
    with sampling(wm, cfg.planner.sampler, cfg.planner.num_inference_steps):
        for name, (fn, n) in module_calls(env, start, b, a).items():
            calls = count_flops(fn)
            walls = time_call(fn, dev, args.warmup, args.repeats)
            rate = calls / statistics.median(walls)
            emit(
                {
                    "row": f"{name} call",
                    "size": f"{b}×{a}",
                    "sampler": f"{wm.sampler} {wm.num_inference_steps}" if "dynamics" in name else "-",
                    "walls": walls,
                    "stats": stats(walls),
                    "candidates_per_s": n / statistics.median(walls),
                    "flops": calls,
                    "flop_per_s": rate,
                    "of_peak": rate / peak,
                },
                rows,
            )
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """All rows as one markdown table."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(row_cells(r)) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run-dir", "--ckpt-dir", dest="run_dir", help="RUN with action/, dynamics/, value/ checkpoints"
    )
    p.add_argument(
        "--store", default=None, help="clip store: data shapes, the start frame, PSNR (default: RUN/store)"
    )
    p.add_argument("--sizes", nargs="+", default=["2x2", "4x4", "8x8"], help="B×A for batched vs loop")
    p.add_argument("--official-sizes", nargs="+", default=["2x2", "4x4"], help="B×A for --sampler/--steps")
    p.add_argument("--sampler", default="ddpm", help="the compared sampler (official FLIP: ddpm)")
    p.add_argument("--steps", type=int, default=500, help="its denoising steps (official FLIP: 500)")
    p.add_argument("--flop-size", default="4x4", help="B×A of the module calls whose FLOPs are counted")
    p.add_argument("--matmul-size", type=int, default=2048)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--out", default=None, help="write the rows and the machine's details as JSON here")
    p.add_argument(
        "overrides", nargs="*", default=[], help="config overrides, e.g. planner.num_inference_steps=10"
    )
    args = p.parse_args(argv)
    if args.run_dir:
        run = Path(args.run_dir)
        missing = [m for m in MODULES if not (run / m).is_dir()]
        if missing:
            p.error(
                f"--run-dir {run}: no trained {', '.join(missing)} (expected RUN/<module>/ of a recipe run: "
                "python recipes/flip_libero.py run_dir=RUN)"
            )
        if args.store is None:
            if not (run / "store" / "store.json").exists():
                p.error(f"--run-dir {run}: no store/ there; name the clip store with --store STORE")
            args.store = str(run / "store")
    if args.store and not (Path(args.store) / "store.json").exists():
        p.error(f"--store {args.store}: not a clip store (no store.json)")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.preset, list(args.overrides))
    env, shapes, source, store = build(args, cfg)
    start, real = start_obs(env, shapes, store)
    info = {
        "command": " ".join(["python", "benchmarks/planner.py", *(sys.argv[1:] if argv is None else argv)]),
        "modules": source,
        "shapes": dataclasses.asdict(shapes),
        "machine": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "device": str(env.world_model.device),
        "ours": f"{cfg.planner.sampler} {cfg.planner.num_inference_steps}",
        "compared": f"{args.sampler} {args.steps}",
        "repeats": args.repeats,
        "warmup": args.warmup,
    }
    for k, v in info.items():
        print(f"{k}: {v}")
    if args.repeats < 5:
        print(f"note: {args.repeats} repeats (< 5): the spreads are not worth quoting")
    if real is None:
        print("note: no --store: plans start from a synthetic frame and PSNR is skipped")
    elif not args.run_dir:
        print("note: random modules: the PSNR column measures nothing")
    load_before = os.getloadavg()
    print(f"load average before: {' '.join(f'{x:.2f}' for x in load_before)}", flush=True)
    rows = planning_rows(args, cfg, env, start, real) + flop_rows(args, cfg, env, start)
    load_after = os.getloadavg()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in load_after)}")
    print(
        "\nTimes are seconds per planning step (H = 1) or per module call; spread = min-max and IQR of the"
        " repeats. batched/loop: ratio of medians (min-max of the paired repeats); vs ours: the compared"
        " sampler's median over ours (batched, same B×A). decode % / DiT %: median share of the step spent"
        " in the VAE decode / the denoiser. FLOPs count matmuls, convolutions and attention only; of peak:"
        " FLOP/s over the best fp32 matmul's.\n"
    )
    print(markdown(rows))
    if args.out:
        doc = {**info, "load_before": load_before, "load_after": load_after, "rows": rows}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1, default=str) + "\n")
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
