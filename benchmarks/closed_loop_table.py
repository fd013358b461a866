"""Pool closed-loop evaluation runs (``flip-rl eval policy``, the recipe's ``eval`` stage) into one success table.

    python benchmarks/closed_loop_table.py --run fv RUN/eval                     # one recipe run's eval stage
    python benchmarks/closed_loop_table.py --run dp EVAL_DP --run f EVAL_F0 EVAL_F20 --out table.md

RUN is a recipe run directory (``python recipes/flip_libero.py run_dir=RUN``: its ``eval/`` holds the
closed-loop results); EVAL_* are ``--run-dir`` folders of ``flip-rl eval policy``.

Each ``--run NAME PATH...`` names a row and the eval output directories (or their ``episodes.jsonl`` /
``closed_loop.json`` files) whose episodes it pools, e.g. one directory per init-state offset. A directory's
``episodes.jsonl`` is read when it has one (every finished episode, an interrupted run's too), else its
``closed_loop.json``. Per row: episodes, successes, success rate with its Wilson 95 % interval (per task and
overall), the init states, mean episode length, and the time split into planning (the planner), control
(the policy) and simulator (the rest of the episode's wall time, rendering included), as shares of the
episodes' time and in ms per env step; "s per plan" is the planning time of one replanning call (one every
``n_action_steps`` env steps). Runs of one row whose settings differ (other than the init-state offset)
are pooled and named in a note below the table.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from flip_rl.evaluation.closed_loop import EPISODES_FILE, read_episode_log, summarize

RESULT_FILE = "closed_loop.json"
# header fields that differ between the runs a row pools on purpose
POOLED_FIELDS = ("init_state_offset",)


def load_run(path: str | Path) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any] | None]:
    """The per-task episodes and the setting of one eval (a directory, or its jsonl / json file); ``({}, None)``
    when it holds neither file."""
    path = Path(path)
    if path.is_dir():
        path = path / EPISODES_FILE if (path / EPISODES_FILE).exists() else path / RESULT_FILE
    if not path.exists():
        return {}, None
    per_task: dict[str, list[dict[str, Any]]] = {}
    if path.suffix == ".jsonl":
        header, episodes = read_episode_log(path)
        for r in episodes:
            per_task.setdefault(r["task"], []).append(r)
        return per_task, (header or {}).get("setting", {})
    result = json.loads(path.read_text())
    for task, episodes in result.get("per_episode", {}).items():
        per_task.setdefault(task, []).extend(episodes)
    return per_task, {k: v for k, v in result.items() if not isinstance(v, dict | list)}


def load_runs(paths: list[str]) -> tuple[dict[str, list[dict[str, Any]]], list[dict[str, Any]]]:
    """Pooled per-task episode results and the settings of the runs at ``paths`` (those holding results)."""
    per_task: dict[str, list[dict[str, Any]]] = {}
    headers = []
    for p in paths:
        run, header = load_run(p)
        if header is None:
            continue
        headers.append(header)
        for task, episodes in run.items():
            per_task.setdefault(task, []).extend(episodes)
    return per_task, headers


def _rate(k: int, n: int, ci: tuple[float, float]) -> str:
    return f"{k}/{n} = {100 * k / max(n, 1):.0f} % [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def _ranges(values: list[int]) -> str:
    """``[0, 1, 2, 5]`` → ``0-2,5``."""
    out: list[str] = []
    for v in sorted(set(values)):
        if out and v == int(out[-1].rsplit("-", 1)[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{v}"
        else:
            out.append(str(v))
    return ",".join(out)


def _differences(headers: list[dict[str, Any]]) -> list[str]:
    keys = sorted({k for h in headers for k in h} - set(POOLED_FIELDS))
    return [k for k in keys if len({json.dumps(h.get(k), sort_keys=True) for h in headers}) > 1]


COLUMNS = (
    "episodes",
    "successes",
    "success rate",
    "95% CI",
    "init states",
    "mean length",
    "time planning / control / simulator",
    "planning ms/step",
    "control ms/step",
    "simulator ms/step",
    "s per plan",
    "s/episode",
)


def row_cells(per_task: dict[str, list[dict[str, Any]]], n_action_steps: int = 8) -> list[str]:
    """The COLUMNS cells of one row of pooled episodes."""
    s = summarize(per_task)
    every = [r for rs in per_task.values() for r in rs]
    steps = max(sum(r["length"] for r in every), 1)
    total = max(sum(r["seconds"] for r in every), 1e-9)
    plans = sum(math.ceil(r["length"] / n_action_steps) for r in every)
    per_plan = f"{s['planning_seconds'] / plans:.2f}" if s["planning_seconds"] > 0 else "no planner"
    split = " / ".join(
        f"{100 * s[k] / total:.0f}" for k in ("planning_seconds", "control_seconds", "env_seconds")
    )
    lo, hi = s["ci95"]
    return [
        str(s["episodes"]),
        str(s["successes"]),
        f"{100 * s['success_rate']:.0f} %",
        f"[{100 * lo:.0f}, {100 * hi:.0f}] %",
        _ranges([r["init_state"] for r in every if r.get("init_state") is not None]),
        f"{s['mean_length']:.0f}",
        f"{split} %",
        f"{s['planning_ms_per_step']:.0f}",
        f"{s['control_ms_per_step']:.1f}",
        f"{1000 * s['env_seconds'] / steps:.0f}",
        per_plan,
        f"{total / len(every):.0f}",
    ]


def table(runs: dict[str, list[str]]) -> str:
    """The markdown table: one row per named run (its episodes pooled), notes below it."""
    tasks: list[str] = []
    merged = {}
    for name, paths in runs.items():
        per_task, headers = load_runs(paths)
        merged[name] = (per_task, headers)
        tasks += [t for t in per_task if t not in tasks]
    head = (
        "| row | " + " | ".join(f"{t} success [95% CI]" for t in tasks) + " | " + " | ".join(COLUMNS) + " |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    notes = []
    for name, (per_task, headers) in merged.items():
        if not any(per_task.values()):
            lines.append(f"| {name} | " + " | ".join("not run" for _ in [*tasks, *COLUMNS]) + " |")
            continue
        cells = []
        for t in tasks:
            rs = per_task.get(t, [])
            k = sum(r["success"] for r in rs)
            cells.append(_rate(k, len(rs), summarize({t: rs})["ci95"]) if rs else "not run")
        n_action_steps = int(headers[0].get("n_action_steps", 8)) if headers else 8
        lines.append(f"| {name} | " + " | ".join(cells + row_cells(per_task, n_action_steps)) + " |")
        diffs = _differences(headers)
        if diffs:
            notes.append(f"- {name}: its runs differ in {', '.join(diffs)} (pooled all the same)")
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", nargs="+", action="append", required=True, metavar=("NAME", "PATH"))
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
