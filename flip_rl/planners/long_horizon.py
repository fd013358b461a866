"""Long-horizon generation eval: plan from the first frame of held-out demos, compare with the real video.

``flip-rl long-horizon --ckpt-dir RUN --store STORE --episodes N`` (RUN holds action/, dynamics/, value/):
for each of N held-out (val) episodes, start from its first frame (the history padded with it, as in
training), plan H = ceil((T - 1) / L) steps (capped by ``planner.max_plan_steps``) so the video plan
covers the demo, and score the plan's frames against the demo's frames 1 .. H·L (the last clip cut at
the demo's end) with PSNR / SSIM / latent L2, per planning step and overall. Methods:
    flip      beam search with the value (B, A from ``planner``)
    flip_nv   the same search picking at random (no value)
    rollout   plain autoregressive rollout of action-module flows (B = A = 1, no search)
Writes ``<out>/metrics.json`` and, per episode and method, an mp4 of the plan with its flows drawn over,
the real video under it and the value curve beside (plus a PNG of its middle frame).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tqdm import tqdm

from flip_rl.config import FlipConfig, apply_threads, load_config
from flip_rl.data.schema import FLOW_POINTS, HISTORY_PIXELS, LANGUAGE_EMBEDDING, PIXELS, TASK_INDEX
from flip_rl.data.spec import DataSpec
from flip_rl.data.store import ClipStore
from flip_rl.errors import InputError
from flip_rl.io import write_text_atomic
from flip_rl.metrics.video import latent_l2, psnr, ssim
from flip_rl.planners.beam_search import PLAN_FLOWS, PLAN_VALUES, PLAN_VIDEOS, BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env
from flip_rl.planners.rollout import autoregressive_rollout
from flip_rl.planners.world_model import FlipWorldModel
from flip_rl.planners.world_model_env import CLIP_PIXELS, QUERY_POINTS, FlipWorldModelEnv
from flip_rl.viz.media import write_mp4, write_png
from flip_rl.viz.plan_video import plan_video_frames

METHODS = ("flip", "flip_nv", "rollout")


def episode_start(rows: TensorDict, language: torch.Tensor, history: int) -> TensorDict:
    """The env observation at an episode's first frame: history = frame 0 repeated h times."""
    frame0 = rows.get(PIXELS)[0]
    return TensorDict(
        {
            HISTORY_PIXELS: frame0[None, None].expand(1, history, *frame0.shape).clone(),
            QUERY_POINTS: rows.get(FLOW_POINTS)[0, :, 0][None].float(),
            LANGUAGE_EMBEDDING: language.float()[None],
        },
        batch_size=[1],
    )


def plan_with(method: str, env: FlipWorldModelEnv, cfg: FlipConfig, start: TensorDict, steps: int) -> dict:
    """Plan ``steps`` steps with one method → {"videos" H×L×V×3×S×S, "flows" H×V×L×K×2, "values" H}."""
    pc = dataclasses.replace(cfg.planner, steps=steps)
    if method == "rollout":
        roll = autoregressive_rollout(env, start, steps, seed=pc.seed)
        videos, flows = roll.get(("next", CLIP_PIXELS))[0], roll.get(env.flow_key)[0]
        values = roll.get(("next", "reward"))[0, :, 0]
    elif method in ("flip", "flip_nv"):
        planner = BeamSearchPlanner(env, dataclasses.replace(pc, use_value=method == "flip"))
        plan = planner(start.clone())
        videos, flows, values = plan.get(PLAN_VIDEOS)[0], plan.get(PLAN_FLOWS)[0], plan.get(PLAN_VALUES)[0]
    else:
        raise InputError(f"unknown method {method!r}; expected one of {METHODS}")
    if torch.isnan(values).any():  # FLIP-NV never scores: value the chosen clips for the curve
        values = env.world_model.score(videos, start.get(LANGUAGE_EMBEDDING).expand(videos.shape[0], -1))
    return {"videos": videos, "flows": flows, "values": values}


def _latents(wm: FlipWorldModel, frames: torch.Tensor) -> torch.Tensor | None:
    ae = getattr(wm.dynamics, "autoencoder", None)
    if ae is None or not callable(getattr(ae, "encode_frames", None)):
        return None
    with torch.no_grad():
        return ae.encode_frames(frames.to(wm.device)).cpu()


def compare(wm: FlipWorldModel, videos: torch.Tensor, real: torch.Tensor) -> dict[str, Any]:
    """Plan videos H×L×V×3×S×S vs the real frames that follow frame 0 (T'×V×3×S×S): per step and overall."""
    steps, length = videos.shape[:2]
    n = min(steps * length, real.shape[0])
    pred = videos.flatten(0, 1)[:n]
    target = real[:n]
    lp, lt = _latents(wm, pred[None]), _latents(wm, target[None])
    per_step = {"psnr": [], "ssim": [], "latent_l2": []}
    for k in range(math.ceil(n / length)):
        sl = slice(k * length, min((k + 1) * length, n))
        per_step["psnr"].append(float(psnr(pred[None, sl], target[None, sl])))
        per_step["ssim"].append(float(ssim(pred[None, sl], target[None, sl])))
        if lp is not None:
            per_step["latent_l2"].append(float(latent_l2(lp[:, sl], lt[:, sl])))
    overall = {"psnr": float(psnr(pred[None], target[None])), "ssim": float(ssim(pred[None], target[None]))}
    if lp is not None:
        overall["latent_l2"] = float(latent_l2(lp, lt))
    else:
        per_step.pop("latent_l2")
    return {"frames": n, "overall": overall, "per_step": per_step}


def real_clip_values(
    wm: FlipWorldModel, real: torch.Tensor, length: int, language: torch.Tensor
) -> torch.Tensor:
    """Values of the real video cut into the plan's clips (the last clip padded with the last frame)."""
    steps = math.ceil(real.shape[0] / length)
    pad = steps * length - real.shape[0]
    frames = torch.cat([real, real[-1:].expand(pad, *real.shape[1:])]) if pad else real
    clips = frames.view(steps, length, *real.shape[1:])
    return wm.score(clips.to(wm.device), language[None].expand(steps, -1).to(wm.device)).cpu()


def evaluate_long_horizon(
    wm: FlipWorldModel,
    store: Any,
    cfg: FlipConfig,
    episodes: int,
    out_dir: str | Path | None = None,
    methods: tuple[str, ...] = METHODS,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the eval (module docstring) on ``episodes`` held-out episodes; returns the metrics dict."""
    shapes = WorldShapes.from_spec(DataSpec.from_store(store, history=cfg.data.history))
    env = make_world_model_env(wm, shapes, seed=cfg.planner.seed)
    eids = store.episode_ids("val")[:episodes] or store.episode_ids()[:episodes]
    if not eids:
        raise InputError("the store has no episodes to plan from")
    out_dir = Path(out_dir) if out_dir is not None else None
    table = store.language_table
    results: dict[str, Any] = {
        "episodes": [],
        "methods": list(methods),
        "planner": dataclasses.asdict(cfg.planner),
    }
    bar = tqdm(total=len(eids) * len(methods), desc="plan", disable=not progress)
    for eid in eids:
        rows = store.episode(eid)
        lang = table[int(rows.get(TASK_INDEX)[0])]
        real = rows.get(PIXELS)[1:]
        steps = min(math.ceil(real.shape[0] / shapes.horizon), cfg.planner.max_plan_steps)
        start = episode_start(rows, lang, shapes.history).to(wm.device)
        real_values = real_clip_values(
            wm, real[: steps * shapes.horizon], shapes.horizon, lang
        )  # planned span
        entry: dict[str, Any] = {"episode": eid, "length": int(rows.shape[0]), "steps": steps, "methods": {}}
        for method in methods:
            t0 = time.perf_counter()
            plan = {k: v.cpu() for k, v in plan_with(method, env, cfg, start, steps).items()}
            seconds = time.perf_counter() - t0
            scores = compare(wm, plan["videos"], real)
            scores["seconds"] = seconds
            scores["values"] = plan["values"].tolist()
            entry["methods"][method] = scores
            if out_dir is not None:
                frames = plan_video_frames(
                    plan["videos"],
                    plan["flows"],
                    plan["values"],
                    real=real,
                    real_values=real_values,
                    title=method,
                )
                write_mp4(out_dir / f"episode{eid}_{method}.mp4", frames, fps=cfg.planner.video_fps)
                write_png(out_dir / f"episode{eid}_{method}.png", frames[len(frames) // 2])
            bar.update(1)
        entry["real_values"] = real_values.tolist()
        results["episodes"].append(entry)
    bar.close()
    results["summary"] = summarize(results)
    if out_dir is not None:
        write_text_atomic(out_dir / "metrics.json", json.dumps(results, indent=2))
    return results


def summarize(results: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Mean over episodes of the overall metrics (and of each planning step's PSNR) per method."""
    out: dict[str, dict[str, float]] = {}
    for method in results["methods"]:
        per = [e["methods"][method] for e in results["episodes"]]
        summary = {k: sum(p["overall"][k] for p in per) / len(per) for k in per[0]["overall"]}
        summary["seconds"] = sum(p["seconds"] for p in per) / len(per)
        longest = max(len(p["per_step"]["psnr"]) for p in per)
        for k in range(longest):
            vals = [p["per_step"]["psnr"][k] for p in per if k < len(p["per_step"]["psnr"])]
            summary[f"psnr_step{k + 1}"] = sum(vals) / len(vals)
        out[method] = summary
    return out


def format_summary(summary: dict[str, dict[str, float]]) -> str:
    """A plain-text table: one row per method."""
    lines = [f"{'method':<9} {'PSNR':>7} {'SSIM':>6} {'latentL2':>9} {'s/plan':>7}   PSNR per step"]
    for method, s in summary.items():
        steps = [s[k] for k in sorted((k for k in s if k.startswith("psnr_step")), key=lambda k: int(k[9:]))]
        lat = f"{s['latent_l2']:9.4f}" if "latent_l2" in s else f"{'-':>9}"
        lines.append(
            f"{method:<9} {s['psnr']:7.2f} {s['ssim']:6.3f} {lat} {s['seconds']:7.1f}   "
            + " ".join(f"{v:.1f}" for v in steps)
        )
    return "\n".join(lines)


def cli_long_horizon(args: argparse.Namespace) -> int:
    """``flip-rl long-horizon --ckpt-dir RUN --store STORE --episodes N [--out DIR] [--preset P] [k=v ...]``."""
    cfg = load_config(args.preset, list(args.overrides))
    apply_threads(cfg)
    if args.episodes < 1:
        raise InputError(f"--episodes {args.episodes}: expected >= 1")
    if not Path(args.ckpt_dir).is_dir():
        raise InputError(f"--ckpt-dir {args.ckpt_dir}: no such directory")
    store = ClipStore.open(args.store, history=cfg.data.history)
    wm = load_world_model(args.ckpt_dir, cfg.planner, cfg.device)
    out = Path(args.out) if args.out else Path(args.ckpt_dir) / "plan_eval"
    results = evaluate_long_horizon(wm, store, cfg, args.episodes, out)
    print(format_summary(results["summary"]))
    print(f"wrote {out}/metrics.json and one mp4 per episode and method")
    return 0
