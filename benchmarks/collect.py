"""Collection speed: LIBERO env steps/s through TorchRL collectors, 1 vs 2 worker processes.

    python benchmarks/collect.py [--steps 300] [--task 0] [--actions expert|random] [--out benchmarks/results/collect.md]

Settings: ``Collector`` (1 env, this process), ``MultiSyncCollector`` and ``MultiAsyncCollector`` (2 env
processes), each without cameras (physics only) and with two 64-px views. The policy follows the scripted
expert of the task (``--actions expert``, the expert runs inside the env) or takes random actions. The rate
counts the ``--steps`` frames after the first batch (env construction and worker start-up excluded; they are
printed separately). With ``ray`` importable, torchrl's ``RayCollector`` (2 Ray actors, set up as
``collect.backend=ray`` does: :func:`flip_rl.rollouts.ray_backend.make_ray_collector`) is timed too;
otherwise a skip line says so (``pip install flip_rl[ray]``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

VIEWS = ("agentview", "robot0_eye_in_hand")


@dataclass
class BenchEnvFactory:
    """Picklable LIBERO env factory (one per worker process): views () = no cameras."""

    suite: str
    task_id: int
    views: tuple[str, ...]
    expert: bool
    image_size: int = 64

    def __call__(self):
        from flip_rl.envs.libero import make_libero_env

        kwargs = {}
        if self.expert:
            from flip_rl.envs.experts import make_expert

            kwargs = dict(expert=make_expert(self.suite, self.task_id), expert_idle_steps=20)
        return make_libero_env(
            self.suite,
            self.task_id,
            image_size=self.image_size,
            views=self.views,
            max_episode_steps=300,
            **kwargs,
        )


def _policy(expert: bool):
    if not expert:
        return None  # the collector's RandomPolicy over the env's action spec
    from flip_rl.rollouts.demos import expert_action_policy

    return expert_action_policy()


def time_collector(kind: str, factory: BenchEnvFactory, steps: int, frames_per_batch: int) -> dict:
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

    t0 = time.perf_counter()
    common = dict(frames_per_batch=frames_per_batch, total_frames=steps + frames_per_batch)
    if kind == "Collector":
        col = Collector(factory, _policy(factory.expert), auto_register_policy_transforms=False, **common)
        workers = 1
    elif kind in ("MultiSyncCollector", "MultiAsyncCollector"):
        cls = MultiSyncCollector if kind == "MultiSyncCollector" else MultiAsyncCollector
        col = cls([factory, factory], _policy(factory.expert), **common)
        workers = 2
    elif kind == "RayCollector":
        from flip_rl.rollouts.ray_backend import make_ray_collector

        # flip_rl's RayCollector set-up (collect.backend=ray): local Ray, CPU actors, first-ready batches
        col = make_ray_collector(
            [factory, factory],
            _policy(factory.expert),
            frames_per_batch=frames_per_batch,
            trajs_per_batch=None,
            total_frames=common["total_frames"],
        )
        workers = 2
    else:
        raise ValueError(kind)
    frames, first, start = 0, None, None
    try:
        for batch in col:
            n = batch.numel()
            if first is None:
                first, start = time.perf_counter() - t0, time.perf_counter()
                continue
            frames += n
    finally:
        col.shutdown()
    seconds = time.perf_counter() - start
    return {
        "collector": kind,
        "workers": workers,
        "frames": frames,
        "seconds": seconds,
        "steps_per_s": frames / seconds,
        "startup_s": first,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300, help="timed env steps per setting")
    p.add_argument("--frames-per-batch", type=int, default=50)
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--actions", choices=("expert", "random"), default="expert")
    p.add_argument("--collectors", default="Collector,MultiSyncCollector,MultiAsyncCollector")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "collect.md"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    kinds = args.collectors.split(",")
    try:
        import ray  # noqa: F401

        kinds.append("RayCollector")
        ray_line = None
    except ImportError:
        ray_line = "RayCollector: SKIP - ray is not installed (optional extra: pip install 'flip_rl[ray]')"
        print(ray_line)
    rows = []
    for views in ((), VIEWS):
        factory = BenchEnvFactory(args.suite, args.task, views, args.actions == "expert")
        for kind in kinds:
            r = time_collector(kind, factory, args.steps, args.frames_per_batch)
            r["cameras"] = "none" if not views else f"{len(views)}×64 px"
            rows.append(r)
            print(
                f"{kind:<20} workers {r['workers']}  cameras {r['cameras']:<8}  {r['frames']} steps in "
                f"{r['seconds']:.1f} s = {r['steps_per_s']:.1f} steps/s  (start-up + first batch {r['startup_s']:.1f} s)",
                flush=True,
            )
    cmd = "python benchmarks/collect.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# Collection speed (LIBERO env steps/s through TorchRL collectors)",
        "",
        f"Command: `{cmd.strip()}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores visible (shared with "
        f"other jobs while measured), torch threads 1 per process; load average {load0:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end.",
        f"Task: {args.suite} task {args.task}; actions: {args.actions}; {args.frames_per_batch} frames per batch; "
        "rate over the frames after the first batch.",
        "",
        "| collector | workers | cameras | steps | seconds | steps/s | start-up + first batch (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['collector']} | {r['workers']} | {r['cameras']} | {r['frames']} | {r['seconds']:.1f} | "
            f"{r['steps_per_s']:.1f} | {r['startup_s']:.1f} |"
        )
    if ray_line:
        lines += ["", ray_line]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
