"""GPU check: one training step of every module and one planning step at PAPER sizes, with times and memory.

    python benchmarks/gpu_check.py [--batch 8] [--steps 3] [--no-amp] [--compile] [--plan-beams 4 --plan-candidates 4]
    python benchmarks/gpu_check.py --cpu-smoke     # paper-size modules, batch 1, 1 step, on CPU (code path check)

Sizes come from ``flip_rl.config.load_config("paper")`` (image 128 px, 2 views, history 16, horizon 16,
23×23 points, 384-d language). On CUDA each step runs under bf16 autocast (``--no-amp`` for fp32) and
optionally ``torch.compile`` (``--compile``); printed: parameters, median step time of ``--steps`` steps after
one warm-up, and peak GPU memory. Without CUDA (and without ``--cpu-smoke``) it prints a skip line, exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import resource
import statistics
import sys
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from flip_rl.config import FlipConfig, load_config
from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING, make_synthetic_sample
from flip_rl.data.value_samples import GOAL, PAIR, START
from flip_rl.modules.action import ActionShapes, make_action_module
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import build_dynamics_module
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
from flip_rl.objectives.action import FlowCVAELoss
from flip_rl.objectives.autoencoder import AutoencoderLoss
from flip_rl.objectives.dynamics import DynamicsLoss
from flip_rl.objectives.policy import PolicyDiffusionLoss
from flip_rl.objectives.value import LIVLoss
from flip_rl.planners.beam_search import BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes, bundle, make_world_model_env
from flip_rl.trainers.value import build_value_module

EMBEDDING_DIM = 384  # all-MiniLM-L6-v2, the packaged sentence encoder


def paper_shapes(cfg: FlipConfig) -> WorldShapes:
    return WorldShapes(
        history=cfg.data.history,
        views=len(cfg.env.views),
        image_size=cfg.env.image_size,
        horizon=cfg.annotate.horizon,
        num_points=cfg.annotate.grid**2,
        embedding_dim=EMBEDDING_DIM,
    )


def sample(shapes: WorldShapes, batch: int, cfg: FlipConfig, device: torch.device) -> TensorDict:
    return make_synthetic_sample(
        batch,
        history=shapes.history,
        horizon=shapes.horizon,
        views=shapes.views,
        image_size=shapes.image_size,
        grid=round(math.sqrt(shapes.num_points)),
        embedding_dim=shapes.embedding_dim,
        action_horizon=cfg.policy.action_horizon,
    ).to(device)


def value_batch(cfg: FlipConfig, shapes: WorldShapes, batch: int, device: torch.device) -> TensorDict:
    c, k, s = cfg.value.clip_length, cfg.value.step_stride, shapes.image_size
    g = torch.Generator().manual_seed(0)

    def clips(n: int) -> torch.Tensor:
        return torch.randint(0, 256, (batch, n, 3, s, s), generator=g, dtype=torch.uint8)

    td = {
        START: clips(c),
        GOAL: clips(c),
        PAIR: clips(c + k),
        LANGUAGE_EMBEDDING: torch.randn(batch, EMBEDDING_DIM),
    }
    return TensorDict(td, batch_size=[batch]).to(device)


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # process max RSS (Linux: KiB)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], None], steps: int, device: torch.device) -> tuple[float, float]:
    """(warm-up seconds, median seconds of ``steps`` further calls)."""
    t0 = time.perf_counter()
    fn()
    sync(device)
    warm = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return warm, statistics.median(times) if times else warm


def train_step_fn(
    module: torch.nn.Module, loss_module, batch: TensorDict, amp: contextlib.AbstractContextManager
):
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with amp:
            out = loss_module(batch.clone())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        if not torch.isfinite(total):
            raise RuntimeError(f"non-finite loss {total}")
        total.backward()
        opt.step()

    return step, sum(p.numel() for p in params)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--batch", type=int, default=8, help="training batch per module (paper trainers use 32-64)"
    )
    p.add_argument("--steps", type=int, default=3, help="timed steps after one warm-up")
    p.add_argument("--no-amp", action="store_true", help="fp32 instead of bf16 autocast")
    p.add_argument("--compile", action="store_true", help="torch.compile each loss module")
    p.add_argument("--plan-beams", type=int, default=None, help="default: the paper planner's beams")
    p.add_argument("--plan-candidates", type=int, default=None)
    p.add_argument("--cpu-smoke", action="store_true", help="run on CPU: batch 1, 1 step, 1 denoising step")
    p.add_argument("--modules", default="autoencoder,action,dynamics,value,policy,plan")
    args = p.parse_args(argv)

    if args.cpu_smoke:
        device = torch.device("cpu")
        args.batch, args.steps, args.compile = 1, 0, False
    elif torch.cuda.is_available():
        device = torch.device("cuda")
    else:
        print(
            "gpu_check: SKIP - no CUDA device (torch.cuda.is_available() is False); --cpu-smoke runs on CPU"
        )
        return 0
    cfg = load_config("paper")
    shapes = paper_shapes(cfg)
    use_amp = not args.no_amp and device.type == "cuda"
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp)
    card = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else "CPU (smoke: sizes only, not timings)"
    )
    print(f"gpu_check on {card}; torch {torch.__version__}; bf16 autocast={use_amp}; compile={args.compile}")
    print(f"paper shapes: {dataclasses.asdict(shapes)}; batch {args.batch}; {args.steps} timed steps")
    wanted = set(args.modules.split(","))
    torch.manual_seed(0)
    batch = sample(shapes, args.batch, cfg, device)
    # its own autoencoder: the dynamics module freezes the one it is built with
    ae = LatentAutoencoder(cfg.autoencoder, shapes.image_size).to(device)
    built: dict[str, torch.nn.Module] = {"autoencoder": ae}
    frozen_ae = LatentAutoencoder(cfg.autoencoder, shapes.image_size).to(device)
    built["action"] = make_action_module(
        cfg.action,
        ActionShapes(shapes.history, shapes.horizon, shapes.views, shapes.embedding_dim, shapes.image_size),
    ).to(device)
    built["dynamics"] = build_dynamics_module(cfg.dynamics, frozen_ae, dataclasses.asdict(shapes)).to(device)
    built["value"] = build_value_module(cfg.value, shapes.image_size, shapes.embedding_dim).to(device)
    built["policy"] = PlanConditionedDiffusionPolicy(cfg.policy, PolicyDims.from_sample(batch)).to(device)
    losses = {
        "autoencoder": lambda: AutoencoderLoss(ae, cfg.autoencoder.kl_weight),
        "action": lambda: FlowCVAELoss(built["action"]),
        "dynamics": lambda: DynamicsLoss(built["dynamics"], cfg.dynamics),
        "value": lambda: LIVLoss(built["value"], cfg.value),
        "policy": lambda: PolicyDiffusionLoss(built["policy"]),
    }
    frames = batch.get(HISTORY_PIXELS)[:, 0].flatten(0, 1)  # B·V frames for the autoencoder
    inputs = {
        "autoencoder": TensorDict({"frames": frames}, batch_size=[frames.shape[0]]),
        "value": value_batch(cfg, shapes, args.batch, device),
    }
    rows = []
    failures = []
    for name, make_loss in losses.items():
        if name not in wanted:
            continue
        reset_peak(device)
        try:
            loss = make_loss().to(device)
            if args.compile:
                loss = torch.compile(loss)
            step, n_params = train_step_fn(built[name], loss, inputs.get(name, batch), amp)
            warm, median = timed(step, args.steps, device)
        except Exception as e:  # report every module, then fail
            failures.append(f"{name}: {type(e).__name__}: {e}")
            print(f"  train {name:<11} FAILED: {type(e).__name__}: {str(e)[:300]}")
            continue
        rows.append((f"train {name}", n_params, warm, median, peak_memory_mb(device)))
        print(
            f"  train {name:<11} {n_params / 1e6:8.2f} M params  warm-up {warm:7.2f} s  "
            f"step {median * 1e3:9.1f} ms  peak {rows[-1][-1]:9.0f} MiB"
        )
    if "plan" in wanted:
        pc = cfg.planner
        if args.cpu_smoke:
            pc = dataclasses.replace(
                pc, num_inference_steps=1, amp_dtype="none" if hasattr(pc, "amp_dtype") else None
            )
        beams = args.plan_beams or (1 if args.cpu_smoke else pc.beams)
        cands = args.plan_candidates or (1 if args.cpu_smoke else pc.candidates)
        if not use_amp:
            pc = dataclasses.replace(pc, amp_dtype="none")
        pc = dataclasses.replace(pc, compile=bool(args.compile))
        reset_peak(device)
        try:
            wm = bundle(built["action"], built["dynamics"], built["value"], pc)
            env = make_world_model_env(wm, shapes)
            start = env.reset(sample(shapes, 1, cfg, device).select(HISTORY_PIXELS, LANGUAGE_EMBEDDING))
            planner = BeamSearchPlanner(env, pc, beams=beams, candidates=cands, steps=1)
            with torch.no_grad():
                warm, median = timed(lambda: planner(start.clone()), args.steps, device)
            rows.append(("plan step", 0, warm, median, peak_memory_mb(device)))
            print(
                f"  plan step   beams {beams} × candidates {cands}, {pc.num_inference_steps} denoising steps: "
                f"warm-up {warm:7.2f} s  step {median * 1e3:9.1f} ms  peak {rows[-1][-1]:9.0f} MiB"
            )
        except Exception as e:
            failures.append(f"plan: {type(e).__name__}: {e}")
            print(f"  plan step FAILED: {type(e).__name__}: {str(e)[:300]}")
    if failures:
        print(f"gpu_check: {len(failures)} failure(s)", file=sys.stderr)
        return 1
    print("gpu_check: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
