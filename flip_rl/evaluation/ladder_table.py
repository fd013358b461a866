"""Closed-loop episodes pooled into success tables: the rows of named eval runs, and the acting ladder.

``table({"dp": [EVAL_DP], "f": [EVAL_F0, EVAL_F20]})`` pools the episodes of each row's eval output directories
(or their ``episodes.jsonl`` / ``closed_loop.json`` files): a directory's ``episodes.jsonl`` is read when it
has one (every finished episode, an interrupted run's too), else its ``closed_loop.json``. Per row: episodes,
successes, success rate with its Wilson 95 % interval (per task and overall), the init states, mean episode
length, and the time split into planning (the planner), control (the policy) and simulator (the rest of the
episode's wall time, rendering included), as shares of the episodes' time and in ms per env step; "s per
plan" is the planning time of one replanning call (one every ``n_action_steps`` env steps). Runs of one row
whose settings differ (other than the init-state offset) are pooled and named in a note below the table.

``ladder_summary(ladder_dir, rows)`` / ``ladder_markdown(summary)``: the acting ladder
(:mod:`flip_rl.evaluation.ladder_rows`), one row per ``ladder_dir/<row>/`` in the ladder's order, as JSON
and as markdown.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flip_rl.evaluation.closed_loop import EPISODES_FILE, read_episode_log, summarize, wilson_interval
from flip_rl.evaluation.ladder_rows import LadderRow
from flip_rl.evaluation.plan_compare import pool_plan_errors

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


# -- the acting ladder -----------------------------------------------------------------------------------
TIME_PARTS = {"planner": "planning_seconds", "policy": "control_seconds", "simulator": "env_seconds"}


def _rate_record(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    k, n = sum(bool(r["success"]) for r in episodes), len(episodes)
    lo, hi = wilson_interval(k, n)
    mean_length = sum(r["length"] for r in episodes) / n if n else None
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "ci95": [lo, hi],
        "mean_length": mean_length,
    }


def ladder_row_summary(row: LadderRow, per_task: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """One ladder row as JSON: what acts and isolates, per task and over all tasks the episodes, successes,
    success rate with its Wilson 95 % interval and mean length (steps), the time split (``seconds`` per
    part, and ``shares`` of the episodes' wall time: planner / policy / simulator), and ``plan_vs_oracle``:
    the plan error against the oracle's pooled over the episodes that recorded it
    (``eval.compare_oracle``, :func:`~flip_rl.evaluation.plan_compare.pool_plan_errors`; None without)."""
    every = [r for rs in per_task.values() for r in rs]
    total = sum(r.get("seconds", 0.0) for r in every)
    seconds = {part: sum(r.get(key, 0.0) for r in every) for part, key in TIME_PARTS.items()}
    return {
        "name": row.name,
        "acts": row.acts,
        "isolates": row.isolates,
        "tasks": {task: _rate_record(rs) for task, rs in per_task.items()},
        **_rate_record(every),
        "seconds": seconds,
        "shares": {part: (s / total if total > 0 else None) for part, s in seconds.items()},
        "init_states": {
            task: sorted(int(r["init_state"]) for r in rs if r.get("init_state") is not None)
            for task, rs in per_task.items()
        },
        "plan_vs_oracle": pool_plan_errors(every),
    }


def ladder_summary(ladder_dir: str | Path, rows: Sequence[LadderRow]) -> dict[str, Any]:
    """The ladder as JSON: ``{"tasks": [...], "rows": [...]}``, one :func:`ladder_row_summary` per row of
    ``rows`` (in that order) from the episodes in ``ladder_dir/<row name>/``; a row with none has 0 episodes."""
    ladder_dir = Path(ladder_dir)
    out_rows, tasks = [], []
    for row in rows:
        per_task, _ = load_run(ladder_dir / row.name)
        tasks += [t for t in per_task if t not in tasks]
        out_rows.append(ladder_row_summary(row, per_task))
    return {"tasks": tasks, "rows": out_rows}


def _percent_cell(record: dict[str, Any]) -> str:
    if not record or not record["episodes"]:
        return "not run"
    lo, hi = record["ci95"]
    return f"{record['successes']}/{record['episodes']} = {100 * record['success_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"


LADDER_COLUMNS = (
    "what acts",
    "isolates",
    "mean length",
    "time planner / policy / simulator",
    "plan ADE vs oracle (px)",
    "plan PSNR vs oracle (dB)",
)


def _plan_error_cells(pooled: dict[str, Any] | None) -> list[str]:
    """The plan-error cells of a row: ADE (px; over the oracle's moving points in brackets) and PSNR (dB);
    blank for a row without them (no world-model plans, or not compared)."""
    if not pooled:
        return ["", ""]

    def num(value: float | None, digits: int) -> str:
        return "n/a" if value is None else f"{value:.{digits}f}"

    ade = num(pooled["ade_px"], 2)
    if pooled.get("ade_moving_px") is not None:
        ade += f" (moving {num(pooled['ade_moving_px'], 2)})"
    return [ade, num(pooled["psnr_db"], 1)]


def ladder_markdown(summary: dict[str, Any]) -> str:
    """The markdown table of a :func:`ladder_summary`: one line per row, each task's success with its Wilson
    95 % interval, all tasks pooled, the mean episode length (steps), the time split (% of wall time) and,
    for rows compared with the oracle's plans, their plan error (blank for the others)."""
    tasks = summary["tasks"]
    head = ["row", *(f"{t} success [95% CI]" for t in tasks), "all tasks [95% CI]", *LADDER_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in summary["rows"]:
        if not r["episodes"]:
            split, length = "not run", "not run"
        else:
            shares = r["shares"]
            split = (
                " / ".join(f"{100 * shares[p]:.0f}" for p in TIME_PARTS) + " %"
                if all(v is not None for v in shares.values())
                else "no time recorded"
            )
            length = f"{r['mean_length']:.0f}"
        cells = [
            r["name"],
            *(_percent_cell(r["tasks"].get(t, {})) for t in tasks),
            _percent_cell(r),
            r["acts"],
            r["isolates"],
            length,
            split,
            *_plan_error_cells(r.get("plan_vs_oracle")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    for variant, info in sorted(summary.get("policies", {}).items()):
        labelled = info.get("labelled_episodes_per_task") or "all"
        lines.append(
            f"\n`{variant}` policy: {info.get('checkpoint', '?')}, trained on the actions of {labelled} "
            "training demos per task"
        )
    return "\n".join(lines) + "\n"
