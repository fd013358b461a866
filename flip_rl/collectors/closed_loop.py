"""Closed-loop evaluation of the acting agent in LIBERO, from LIBERO's fixed initial states.

    result = evaluate_closed_loop(cfg, "runs/tiny/policy", world_model_dir="runs/tiny",
                                  suite="libero_10", tasks=[0, 1], episodes=2, out_dir="runs/tiny/eval")

For each task a TorchRL ``Collector`` runs the :class:`~flip_rl.collectors.agent.ActingAgent` in the
LIBERO env (``trajs_per_batch=1``: one complete episode per yield), cycling through the fixed initial
states from ``init_state_offset``. An episode ends at the first successful step or after
``max_episode_steps``. Reported: success per task and overall (with a Wilson 95% interval), mean
episode length, planning / control / simulator time; one mp4 per episode (both camera views, the
current video plan with its flow tracks) when ``video`` is on.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import InitTracker, TransformedEnv
from tqdm.auto import tqdm

from flip_rl.collectors.agent import REPLANNED, ActingAgent
from flip_rl.config import FlipConfig
from flip_rl.data.schema import PIXELS
from flip_rl.errors import InputError
from flip_rl.io import write_text_atomic


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def make_agent(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    world_model_dir: str | Path | None = None,
    device: str = "cpu",
    record_plans: bool = False,
) -> ActingAgent:
    """The acting agent: the trained policy (+ the beam-search planner over the trained world model)."""
    from flip_rl.data.language import make_language_encoder
    from flip_rl.trainers.policy import load_policy

    policy = load_policy(policy_ckpt, device=device, cfg=cfg.policy)
    encoder_name = getattr(policy, "language_encoder_name", None) or cfg.data.language_encoder
    planner = None
    if policy.network.use_flow or policy.network.use_video:
        if world_model_dir is None:
            raise InputError(f"policy variant {policy.cfg.variant!r} plans: give the world model --ckpt-dir")
        from flip_rl.planners.beam_search import BeamSearchPlanner
        from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env

        d = policy.dims
        shapes = WorldShapes(d.history, d.views, d.image_size, d.plan_horizon, d.num_points, d.embedding_dim)
        world_model = load_world_model(world_model_dir, cfg.planner, device=device)
        planner = BeamSearchPlanner(make_world_model_env(world_model, shapes, seed=cfg.seed), cfg.planner)
    return ActingAgent(
        policy,
        planner,
        n_action_steps=cfg.policy.n_action_steps,
        language_encoder=make_language_encoder(encoder_name),
        record_plans=record_plans,
    ).to(device)


def make_agent_env(cfg: FlipConfig, suite: str, task_id: int, image_size: int, init_state_offset: int):
    """LIBERO task env (views of the config) with an ``is_init`` flag, cycling init states from the offset."""
    from flip_rl.envs.libero import make_libero_env

    env = make_libero_env(
        suite,
        task_id,
        image_size=image_size,
        views=cfg.env.views,
        settle_steps=cfg.env.settle_steps,
        max_episode_steps=cfg.eval.max_episode_steps or cfg.env.max_episode_steps,
        antialias=cfg.env.antialias,
        init_state_mode="cycle",
        group_repeats=1,
        group_id_mode="init_state",  # stamps each step with its init state index ("group_id")
    )
    # the cycle starts at the offset: episodes use init states offset, offset + 1, ... (mod their number)
    env._episode_count = int(init_state_offset)
    return TransformedEnv(env, InitTracker())


def episode_frames(traj, agent: ActingAgent, scale: int = 2) -> list[np.ndarray]:
    """RGB frames of one episode: every camera view, the current video plan's first view at the step executed,
    and (when the plan has flows) the same plan frame under its flow tracks (the dots of a whole grid would
    hide the plan if drawn on the only copy)."""
    from flip_rl.viz.plan_video import _hwc, draw_tracks

    pixels = traj.get(PIXELS)  # T×V×3×H×W
    replanned = traj.get(REPLANNED).reshape(-1).tolist()
    plans = list(agent.plan_log)
    frames, plan_i, since = [], -1, 0
    for t in range(pixels.shape[0]):
        if replanned[t]:
            plan_i, since = min(plan_i + 1, len(plans) - 1), 0
        cols = [_hwc(pixels[t, v], scale) for v in range(pixels.shape[1])]
        if 0 <= plan_i < len(plans) and "video" in plans[plan_i]:
            video, flow = plans[plan_i]["video"], plans[plan_i].get("flow")
            j = min(since, video.shape[0] - 1)
            img = _hwc(video[j, 0], scale)
            cols.append(img)
            if flow is not None:
                cols.append(draw_tracks(img.copy(), flow[0].transpose(0, 1), j, scale))
        frames.append(np.concatenate(cols, axis=1))
        since += 1
    return frames


def run_task(
    agent: ActingAgent,
    env,
    episodes: int,
    video_dir: Path | None = None,
    desc: str = "episodes",
    keep: list | None = None,
) -> list[dict[str, Any]]:
    """Run ``episodes`` complete episodes with a TorchRL ``Collector``; per-episode results.

    ``keep``: a list that receives each episode's trajectory (TensorDict[T], TorchRL layout)."""
    from torchrl.collectors import Collector

    collector = Collector(env, agent, frames_per_batch=1, total_frames=-1, trajs_per_batch=1)
    out: list[dict[str, Any]] = []
    try:
        bar = tqdm(total=episodes, desc=desc)
        t0 = time.perf_counter()
        plan0, ctrl0 = agent.planning_seconds, agent.control_seconds
        agent.plan_log.clear()
        for batch in collector:
            traj = batch[0][batch[0].get(("collector", "mask"))]
            seconds = time.perf_counter() - t0
            flags = traj.get(("next", "success"), None)
            success = bool(flags.any()) if flags is not None else False
            result = {
                "init_state": int(traj.get("group_id")[0].item()) if "group_id" in traj.keys() else None,
                "success": success,
                "length": int(traj.shape[0]),
                "planning_seconds": agent.planning_seconds - plan0,
                "control_seconds": agent.control_seconds - ctrl0,
                "seconds": seconds,
            }
            result["env_seconds"] = seconds - result["planning_seconds"] - result["control_seconds"]
            if video_dir is not None:
                from flip_rl.viz.media import write_mp4

                path = video_dir / f"{desc}_init{result['init_state']}_{'ok' if success else 'fail'}.mp4"
                write_mp4(path, episode_frames(traj, agent), fps=20)
                result["video"] = str(path)
            out.append(result)
            if keep is not None:
                keep.append(traj)
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success'] for r in out)}/{len(out)}")
            if len(out) >= episodes:
                break
            t0 = time.perf_counter()
            plan0, ctrl0 = agent.planning_seconds, agent.control_seconds
            agent.plan_log.clear()
        bar.close()
    finally:
        collector.shutdown()
    return out


def summarize(per_task: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Success rates per task and overall with Wilson intervals, mean lengths and time split."""
    tasks = {}
    every = [r for rs in per_task.values() for r in rs]
    for name, rs in per_task.items():
        k = sum(r["success"] for r in rs)
        tasks[name] = {
            "episodes": len(rs),
            "successes": k,
            "success_rate": k / max(len(rs), 1),
            "ci95": wilson_interval(k, len(rs)),
            "mean_length": float(np.mean([r["length"] for r in rs])) if rs else float("nan"),
        }
    k = sum(r["success"] for r in every)
    steps = max(sum(r["length"] for r in every), 1)
    return {
        "tasks": tasks,
        "episodes": len(every),
        "successes": k,
        "success_rate": k / max(len(every), 1),
        "ci95": wilson_interval(k, len(every)),
        "mean_length": float(np.mean([r["length"] for r in every])) if every else float("nan"),
        "planning_seconds": sum(r["planning_seconds"] for r in every),
        "control_seconds": sum(r["control_seconds"] for r in every),
        "env_seconds": sum(r["env_seconds"] for r in every),
        "planning_ms_per_step": 1000 * sum(r["planning_seconds"] for r in every) / steps,
        "control_ms_per_step": 1000 * sum(r["control_seconds"] for r in every) / steps,
    }


def _run_tasks(cfg, agent, suite, tasks, episodes, video_dir, per_task) -> None:
    """Run every task's episodes into ``per_task`` (one env per task, closed after)."""
    for task_id in tasks:
        env = make_agent_env(cfg, suite, task_id, agent.policy.dims.image_size, cfg.eval.init_state_offset)
        try:
            torch.manual_seed(cfg.seed + task_id)
            per_task[f"{suite}/{task_id}"] = run_task(agent, env, episodes, video_dir, desc=f"task{task_id}")
        finally:
            env.close()


def evaluate_closed_loop(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    world_model_dir: str | Path | None = None,
    *,
    suite: str | None = None,
    tasks: list[int] | None = None,
    episodes: int | None = None,
    out_dir: str | Path | None = None,
    agent: ActingAgent | None = None,
) -> dict[str, Any]:
    """Success of the agent on ``tasks`` of ``suite`` (defaults from ``cfg.env`` / ``cfg.eval``).

    ``agent`` replaces the one built from ``policy_ckpt`` / ``world_model_dir`` (e.g. with another planner).
    Writes ``out_dir/closed_loop.json`` (and the episode videos) when ``out_dir`` is given.
    """
    suite = suite or cfg.env.suite
    tasks = list(cfg.env.tasks if tasks is None else tasks)
    episodes = int(cfg.eval.episodes_per_task if episodes is None else episodes)
    if episodes < 1:
        raise InputError(f"episodes={episodes}; expected >= 1")
    out = Path(out_dir) if out_dir is not None else None
    video_dir = out / "videos" if (out is not None and cfg.eval.video) else None
    if agent is None:
        agent = make_agent(cfg, policy_ckpt, world_model_dir, device=cfg.device)
    agent.record_plans = video_dir is not None
    per_task: dict[str, list[dict[str, Any]]] = {}
    threads = torch.get_num_threads()
    if cfg.policy.acting_threads > 0 and str(cfg.device).startswith("cpu"):
        torch.set_num_threads(cfg.policy.acting_threads)
    try:
        _run_tasks(cfg, agent, suite, tasks, episodes, video_dir, per_task)
    finally:
        torch.set_num_threads(threads)
    result = {
        "variant": agent.policy.cfg.variant,
        "suite": suite,
        "inference_steps": agent.policy.cfg.inference_steps,
        "n_action_steps": agent.n_action_steps,
        "init_state_offset": cfg.eval.init_state_offset,
        **summarize(per_task),
        "per_episode": per_task,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "closed_loop.json", json.dumps(result, indent=2))
    return result
