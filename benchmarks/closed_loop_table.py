"""Merge closed-loop evaluation runs (``closed_loop.json`` of ``flip-rl eval policy``) into one success table.

    python benchmarks/closed_loop_table.py --run dp /tmp/cl8/dp/eval_off* --run f /tmp/cl8/f/eval_off* \
        --out benchmarks/results/policy_closed_loop.md

Each ``--run NAME DIR...`` names a variant and the eval output directories whose episodes it pools
(e.g. one directory per init-state offset). Episodes are pooled per task; success rates carry a Wilson 95%
interval; time is split into planning (the planner), control (the policy) and simulator (everything else
of the episode's wall time, rendering included), per env step; "s per plan" is the planning time of one
replanning call (one every ``n_action_steps`` env steps).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from flip_rl.collectors.closed_loop import summarize


def load_runs(dirs: list[str]) -> tuple[dict[str, list[dict]], list[dict]]:
    """Pooled per-task episode results and the run headers (variant, settings) of ``dirs``."""
    per_task: dict[str, list[dict]] = {}
    headers = []
    for d in dirs:
        path = Path(d) / "closed_loop.json"
        if not path.exists():
            continue
        result = json.loads(path.read_text())
        headers.append({k: v for k, v in result.items() if not isinstance(v, dict | list)})
        for task, episodes in result["per_episode"].items():
            per_task.setdefault(task, []).extend(episodes)
    return per_task, headers


def _rate(k: int, n: int, ci: tuple[float, float]) -> str:
    return f"{k}/{n} = {100 * k / max(n, 1):.0f} % [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def table(runs: dict[str, list[str]]) -> str:
    """The markdown table: one row per variant."""
    tasks: list[str] = []
    merged = {}
    n_action_steps: dict[str, int] = {}
    for name, dirs in runs.items():
        per_task, headers = load_runs(dirs)
        if headers:
            n_action_steps[name] = int(headers[0].get("n_action_steps", 8))
        merged[name] = (per_task, summarize(per_task) if per_task else None)
        tasks += [t for t in per_task if t not in tasks]
    head = (
        "| variant | "
        + " | ".join(f"{t} success [95% CI]" for t in tasks)
        + " | overall [95% CI] | init states | mean length | s per plan | planning ms/step | control ms/step"
        " | simulator ms/step | s/episode |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, (per_task, s) in merged.items():
        if s is None:
            lines.append(f"| {name} | " + " | ".join("not run" for _ in tasks) + " | not run |" + " |" * 7)
            continue
        cells = []
        for t in tasks:
            ts = s["tasks"].get(t)
            cells.append(_rate(ts["successes"], ts["episodes"], ts["ci95"]) if ts else "not run")
        every = [r for rs in per_task.values() for r in rs]
        steps = max(sum(r["length"] for r in every), 1)
        plans = sum(math.ceil(r["length"] / n_action_steps.get(name, 8)) for r in every)
        per_plan = f"{s['planning_seconds'] / plans:.2f}" if s["planning_seconds"] > 0 else "no planner"
        inits = sorted({r["init_state"] for r in every if r.get("init_state") is not None})
        lines.append(
            f"| {name} | "
            + " | ".join(cells)
            + f" | {_rate(s['successes'], s['episodes'], s['ci95'])} | {','.join(map(str, inits))}"
            f" | {s['mean_length']:.0f} | {per_plan} | {s['planning_ms_per_step']:.0f} | {s['control_ms_per_step']:.1f}"
            f" | {1000 * s['env_seconds'] / steps:.0f} | {sum(r['seconds'] for r in every) / len(every):.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", nargs="+", action="append", required=True, metavar=("NAME", "DIR"))
    p.add_argument("--out", default=None, help="write the table here (markdown) as well as printing it")
    args = p.parse_args(argv)
    runs = {r[0]: r[1:] for r in args.run}
    text = table(runs)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
