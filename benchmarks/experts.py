"""Benchmark of the scripted LIBERO experts over LIBERO's fixed initial states, without cameras.

For every task (or ``--tasks``) and the first ``--init-states`` of its 50 fixed initial states:
success rate (LIBERO's rule: the first successful step), success held after the expert has released
and retreated, mean episode length (steps to the first success; all steps if it never succeeded),
seconds per episode. Prints and writes the table with the command to ``benchmarks/results/experts.md``
(rewritten after each task, so a long run leaves its finished rows behind).

    nice -n 10 python benchmarks/experts.py --tasks 0 1 5 7 --init-states 50
"""

from __future__ import annotations

import argparse
import datetime as dt
import multiprocessing as mp
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from flip_rl.io import write_text_atomic

RESULTS = Path(__file__).parent / "results" / "experts.md"


def run_task(args: tuple[str, int, list[int], int, int, int]) -> dict:
    """All episodes of one task in this process (one env): per-episode results and timings.

    Episode ``i`` resets with NumPy seed ``seed + i`` (it places the fixtures LIBERO's init states do
    not hold, e.g. task 5's caddy), so every episode is reproducible on its own.
    """
    suite, task_id, indices, max_steps, settle, seed = args
    from flip_rl.envs.experts import make_expert
    from flip_rl.envs.experts.rollout import (
        EpisodeResult,
        libero_init_states,
        libero_task,
        make_state_env,
        run_expert_episode,
    )

    task = libero_task(suite, task_id)
    env = make_state_env(suite, task_id)
    states = libero_init_states(suite, task_id)
    expert = make_expert(suite, task_id)
    episodes = []
    for i in indices:
        try:
            r = run_expert_episode(
                env, expert, states[i], max_steps=max_steps, settle_steps=settle, seed=seed + i
            )
        except Exception as err:  # an expert bug fails its episode, not the whole benchmark
            print(f"  task {task_id} init {i}: ERROR {type(err).__name__}: {err}", flush=True)
            r = EpisodeResult(success=False, held_success=False, length=0, total_steps=0, seconds=0.0)
        episodes.append({"init": i, **r.__dict__})
        print(
            f"  task {task_id} init {i:2d}: success={r.success} held={r.held_success} "
            f"len={r.length} total={r.total_steps} {r.seconds:.1f}s",
            flush=True,
        )
    env.close()
    return {"task": task_id, "language": task.language, "episodes": episodes}


def summarise(result: dict) -> dict:
    eps = result["episodes"]
    steps = sum(e["total_steps"] for e in eps)
    seconds = sum(e["seconds"] for e in eps)
    return {
        "task": result["task"],
        "language": result["language"],
        "n": len(eps),
        "success": float(np.mean([e["success"] for e in eps])),
        "held": float(np.mean([e["held_success"] for e in eps])),
        "length": float(np.mean([e["length"] for e in eps])),
        "seconds": seconds / len(eps),
        "ms_per_step": 1000 * seconds / max(steps, 1),
        "failed": [e["init"] for e in eps if not e["success"]],
    }


def table(rows: list[dict], command: str, started: str, wall: float) -> str:
    lines = [
        "# Scripted experts on LIBERO fixed initial states (no cameras)",
        "",
        f"Command: `{command}`",
        "",
        f"Started {started} UTC; wall time {wall / 60:.1f} min. Success: LIBERO's rule (first successful "
        "step). Held: success still true after the expert released its last object and retreated. "
        "Episode i resets with NumPy seed SEED + i (`--seed`, default 0): it places the jointless fixtures "
        "LIBERO's init states do not hold (task 5's caddy, within 6 cm). "
        "Length: steps to the first success (all steps if never successful), after 20 unrecorded settle "
        "steps. s/episode includes the settle steps and the steps after the first success. "
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} "
        "when this file was written; other jobs on the machine make the times upper bounds.",
        "",
        "| task | language | init states | success | held after release | mean length (steps) "
        "| s / episode | ms / step | failed init states |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['language']} | {r['n']} | {100 * r['success']:.0f} % | {100 * r['held']:.0f} % "
            f"| {r['length']:.0f} | {r['seconds']:.1f} | {r['ms_per_step']:.0f} | "
            f"{', '.join(map(str, r['failed'])) or '-'} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--tasks", type=int, nargs="+", default=list(range(10)))
    p.add_argument("--init-states", type=int, default=50, help="the first N fixed initial states per task")
    p.add_argument("--first-init-state", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="processes, one env each (tasks split over them)")
    p.add_argument("--max-steps", type=int, default=1200)
    p.add_argument("--settle-steps", type=int, default=20)
    p.add_argument(
        "--seed", type=int, default=0, help="episode i resets with NumPy seed SEED + i (fixture placement)"
    )
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.init_states < 1 or args.workers < 1:
        p.error("--init-states and --workers must be >= 1")
    command = "python " + " ".join(
        shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]
    )
    started = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M")
    t0 = time.perf_counter()
    indices = list(range(args.first_init_state, args.first_init_state + args.init_states))
    jobs = [(args.suite, t, indices, args.max_steps, args.settle_steps, args.seed) for t in args.tasks]
    rows: list[dict] = []

    def record(result: dict) -> None:
        rows.append(summarise(result))
        rows.sort(key=lambda r: r["task"])
        text = table(rows, command, started, time.perf_counter() - t0)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out, text)
        print(text, flush=True)

    if args.workers == 1:
        for job in jobs:
            record(run_task(job))
    else:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for result in pool.imap_unordered(run_task, jobs):
                record(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
