"""Where a closed-loop LIBERO env step goes: physics, each camera view's render, the rest of the env, the policy.

    OMP_NUM_THREADS=1 python benchmarks/env_step_parts.py                      # LIBERO-10 task 5, 64 px, 200 steps
    OMP_NUM_THREADS=1 python benchmarks/env_step_parts.py --policy dp --steps 100

Steps the env of the closed-loop evaluation (``make_libero_env``, two views, no anti-aliasing) through
TorchRL's ``env.step`` exactly as an evaluation does, and times its parts by wrapping, on this one env
instance, the calls ``FlipLiberoEnv._step`` makes: the robosuite step (controller and physics substeps),
the kinematics refresh (``mj_forward``), the low-dimensional observables, one offscreen render per view and
the success check; "env rest" is what is left of ``env.step`` (TorchRL's wrapper, the observation's
tensors). The policy is ``random`` (uniform actions in [-0.3, 0.3]), ``zero``, or ``dp``: the ``dp``
acting agent of the config's policy settings with random weights (one chunk of actions every
``n_action_steps`` env steps; its time is what a trained ``dp`` of that size costs). Prints wall-clock ms
per env step for each part (mean and median over the steps) and its share of the total.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import torch


class PartTimer:
    """Wall-clock seconds per named part, per env step; calls nested inside an outer timed call count
    towards the outer one only."""

    def __init__(self) -> None:
        self.step: dict[str, float] = defaultdict(float)
        self.steps: list[dict[str, float]] = []
        self._depth = 0

    def wrap(self, fn: Callable, name: str | Callable[..., str]) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._depth:
                return fn(*args, **kwargs)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.step[name(*args, **kwargs) if callable(name) else name] += time.perf_counter() - t0
                self._depth -= 1

        return timed

    def end_step(self, **extra: float) -> None:
        self.step.update(extra)
        self.steps.append(dict(self.step))
        self.step = defaultdict(float)


def instrument(env: Any, timer: PartTimer) -> None:
    """Time the calls of the env's step on this instance (again after each reset: LIBERO rebuilds its sim)."""
    raw = env.raw_env
    raw.step = timer.wrap(type(raw).step.__get__(raw), "physics (robosuite step)")
    raw.check_success = timer.wrap(type(raw).check_success.__get__(raw), "success check")
    inner = raw.env
    inner._get_observations = timer.wrap(type(inner)._get_observations.__get__(inner), "low-dim observables")
    sim = raw.sim
    sim.forward = timer.wrap(type(sim).forward.__get__(sim), "mj_forward")
    sim.render = timer.wrap(
        type(sim).render.__get__(sim), lambda *a, camera_name=None, **k: f"render {camera_name}"
    )


def make_policy(kind: str, env: Any, cfg: Any) -> Callable:
    """``td -> td with "action"``: random, zero, or the dp acting agent of ``cfg.policy`` (random weights)."""
    rng = np.random.default_rng(0)
    if kind == "random":

        def act(td):
            td["action"] = torch.as_tensor(rng.uniform(-0.3, 0.3, 7), dtype=torch.float32)
            return td

        return act
    if kind == "zero":

        def act(td):
            td["action"] = torch.zeros(7)
            return td

        return act
    from flip_rl.testing.agents import random_dp_agent

    return random_dp_agent(cfg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--task", type=int, default=5)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--policy", choices=("random", "zero", "dp"), default="random")
    p.add_argument("--warmup", type=int, default=5, help="steps not counted (first renders build buffers)")
    p.add_argument("--out", default=None, help="also write the table here (markdown)")
    command = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(command)
    torch.set_num_threads(1)
    from torchrl.envs import InitTracker, TransformedEnv

    from flip_rl.config import FlipConfig
    from flip_rl.envs.libero import make_libero_env

    cfg = FlipConfig()
    cfg.env.image_size = args.image_size
    load0 = os.getloadavg()
    base = make_libero_env(
        args.suite,
        args.task,
        image_size=args.image_size,
        views=cfg.env.views,
        settle_steps=cfg.env.settle_steps,
        max_episode_steps=args.steps + args.warmup + 1,
        antialias=False,
    )
    env = TransformedEnv(base, InitTracker())
    policy = make_policy(args.policy, base, cfg)
    timer = PartTimer()
    t0 = time.perf_counter()
    td = env.reset()
    reset_s = time.perf_counter() - t0
    instrument(base, timer)
    with torch.no_grad():
        for i in range(args.warmup + args.steps):
            t0 = time.perf_counter()
            td = policy(td)
            t1 = time.perf_counter()
            td = env.step(td)["next"]
            t2 = time.perf_counter()
            parts = sum(timer.step.values())
            timer.end_step(**{"policy": t1 - t0, "env rest": (t2 - t1) - parts, "total": t2 - t0})
            if i + 1 == args.warmup:
                timer.steps.clear()
    env.close()
    load1 = os.getloadavg()
    steps = timer.steps
    names = [n for n in steps[0] if n != "total"]
    order = sorted(names, key=lambda n: -sum(s.get(n, 0.0) for s in steps))
    total = sum(s["total"] for s in steps)
    lines = [
        f"{args.suite} task {args.task}, {args.image_size} px, views {', '.join(cfg.env.views)}, "
        f"policy {args.policy}, {len(steps)} steps after {args.warmup} warm-up; reset {1000 * reset_s:.0f} ms",
        f"machine: {platform.machine()} {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}; load average {load0[0]:.2f} before, {load1[0]:.2f} after",
        "",
        "| part | mean ms/step | median ms/step | share |",
        "|---|---:|---:|---:|",
    ]
    for n in order:
        values = [1000 * s.get(n, 0.0) for s in steps]
        share = 100 * sum(values) / (1000 * total)
        lines.append(
            f"| {n} | {statistics.fmean(values):.2f} | {statistics.median(values):.2f} | {share:.1f} % |"
        )
    values = [1000 * s["total"] for s in steps]
    lines.append(f"| total | {statistics.fmean(values):.2f} | {statistics.median(values):.2f} | 100 % |")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        with open(args.out, "a") as f:
            f.write(
                f"`{' '.join(['OMP_NUM_THREADS=1 python benchmarks/env_step_parts.py', *command])}`\n\n{text}\n"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
