"""The run report: ``report.md`` with every stage's metric tables, training curves and links to media.

Reads what the stages left in a run directory (``stages/<stage>.json``, TorchRL CSV logs under
``<module>/logs``, PNG/MP4 files, the acting ladder's ``ladder/ladder.json``) and writes ``report.md`` beside
them, plus ``training_curves.png``. The world model's targets (the ``evaluate_modules`` stage's ``targets``
records) get a table per module beside that module's sample picture.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from flip_rl.evaluation.ladder_table import ladder_markdown
from flip_rl.io import write_text_atomic
from flip_rl.metrics.targets import format_number

MODULES = ("autoencoder", "action", "dynamics", "value", "policy")
# the sample picture each world-model module's evaluation writes into its folder
TARGET_PICTURES = {"action": "flows.png", "dynamics": "samples.png", "value": "value_curves.png"}


def read_scalar_logs(log_dir: Path) -> dict[str, np.ndarray]:
    """TorchRL CSVLogger output (``<exp>/scalars/<name>.csv`` of ``step,value``) → {name: N×2 array}."""
    curves = {}
    for csv in sorted(log_dir.rglob("scalars/**/*.csv")):
        rows = [line.split(",") for line in csv.read_text().splitlines() if line.strip()]
        if rows:
            name = str(csv.relative_to(log_dir).with_suffix("")).replace("/scalars/", "/")
            curves[name] = np.asarray(rows, dtype=np.float64)
    return curves


def plot_training_curves(run_dir: Path, out: Path) -> Path | None:
    """One panel per module: its total training loss (and validation loss/ADE where logged) vs step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    ladder_policies = sorted(d.name for d in run_dir.glob("policy_*") if d.is_dir())  # the acting ladder's
    for module in (*MODULES, *ladder_policies):
        logs = run_dir / module / "logs"
        if logs.exists():
            curves = {k: v for k, v in read_scalar_logs(logs).items() if k.endswith("train/loss")}
            if curves:
                panels.append((module, curves))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.8), squeeze=False)
    for ax, (module, curves) in zip(axes[0], panels, strict=True):
        for name, arr in curves.items():
            ax.plot(arr[:, 0], arr[:, 1], label=name.split("/")[-1])
        ax.set_title(module)
        ax.set_xlabel("step")
        ax.set_yscale("log")
    axes[0][0].set_ylabel("training loss")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _is_table(d: Any) -> bool:
    """A dict of dicts of scalars (rows × columns)."""
    return (
        isinstance(d, dict)
        and bool(d)
        and all(
            isinstance(r, dict) and r and all(not isinstance(x, dict | list) for x in r.values())
            for r in d.values()
        )
    )


def markdown_table(rows: dict[str, dict[str, Any]]) -> str:
    cols: list[str] = []
    for r in rows.values():
        cols += [c for c in r if c not in cols]
    lines = ["| | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |")
    return "\n".join(lines)


def section(name: str, result: dict[str, Any], depth: int = 3) -> list[str]:
    """Markdown for one stage result: scalars as a two-column table, nested tables as tables."""
    out = [f"{'#' * depth} {name}", ""]
    scalars = {k: v for k, v in result.items() if not isinstance(v, dict | list)}
    if scalars:
        out += ["| | |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in scalars.items()] + [""]
    for k, v in result.items():
        if _is_table(v):
            out += [f"**{k}**", "", markdown_table(v), ""]
        elif isinstance(v, dict) and v and depth < 5:
            out += section(f"{name} / {k}", v, depth + 1)
    return out


def _with_unit(x: Any, unit: str) -> str:
    text = format_number(x)
    return text if text == "n/a" else text + unit


def targets_section(run_dir: Path, evaluated: dict[str, Any]) -> tuple[list[str], set[Path]]:
    """Markdown of the world model's targets from the ``evaluate_modules`` stage result: per module a table
    (figure, baseline, target, met) above its sample picture; and the pictures it showed."""
    lines: list[str] = []
    shown: set[Path] = set()
    for module, picture in TARGET_PICTURES.items():
        records = (evaluated.get(module) or {}).get("targets") or []
        if not records:
            continue
        lines += [f"### {module}", "", "| figure | baseline | target | met |", "|---|---|---|---|"]
        for r in records:
            unit = r.get("unit", "")
            lines.append(
                f"| {r['name']} {_with_unit(r['value'], unit)} | {r['baseline_name']} "
                f"{_with_unit(r['baseline'], unit)} | {r['target']} | {'yes' if r['met'] else 'no'} |"
            )
        lines.append("")
        path = run_dir / module / picture
        if path.exists():
            lines += [f"![{module} samples]({path.relative_to(run_dir)})", ""]
            shown.add(path)
    if lines:
        lines = ["## World-model targets", "", *lines]
    return lines, shown


def write_report(run_dir: str | Path) -> Path:
    """Write ``run_dir/report.md`` from the stage results and media found in ``run_dir``."""
    run_dir = Path(run_dir)
    lines = [f"# flip_rl run report: `{run_dir}`", ""]
    cfg_file = run_dir / "config.json"
    if cfg_file.exists():
        cfg = json.loads(cfg_file.read_text())
        lines += [
            f"Preset `{cfg.get('preset')}`; tasks {cfg.get('env', {}).get('tasks')} of "
            f"{cfg.get('env', {}).get('suite')}; {cfg.get('env', {}).get('image_size')} px; "
            f"full config in `config.json`. Every number below was measured by this run.",
            "",
        ]
    stages = sorted((run_dir / "stages").glob("*.json"), key=lambda p: p.stat().st_mtime)
    if stages:
        lines += ["## Stages", "", "| stage | seconds | made | output |", "|---|---|---|---|"]
        results = {p.stem: json.loads(p.read_text()) for p in stages}
        for name, r in results.items():
            lines.append(
                f"| {name} | {_fmt(r.get('seconds', ''))} | {r.get('made', '')} | `{r.get('where', '')}` |"
            )
        lines.append("")
    else:
        results = {}
    curves = plot_training_curves(run_dir, run_dir / "training_curves.png")
    if curves is not None:
        lines += ["## Training curves", "", f"![training curves]({curves.relative_to(run_dir)})", ""]
    ladder = run_dir / "ladder" / "ladder.json"
    if ladder.exists():
        lines += ["## Acting ladder", "", ladder_markdown(json.loads(ladder.read_text())), ""]
    target_lines, shown = targets_section(run_dir, results.get("evaluate_modules", {}))
    lines += target_lines
    lines += ["## Metrics", ""]
    for name, r in results.items():
        body = {k: v for k, v in r.items() if k not in ("where", "seconds", "files", "made")}
        if body:
            lines += section(name, body)
    pngs = sorted(p for p in run_dir.rglob("*.png") if p.name != "training_curves.png" and p not in shown)
    mp4s = sorted(run_dir.rglob("*.mp4"))
    if pngs:
        lines += ["## Pictures", ""] + [f"![{p.stem}]({p.relative_to(run_dir)})" for p in pngs[:24]] + [""]
    if mp4s:
        lines += ["## Videos", ""] + [
            f"- [{p.relative_to(run_dir)}]({p.relative_to(run_dir)})" for p in mp4s[:40]
        ]
        lines.append("")
    path = run_dir / "report.md"
    write_text_atomic(path, "\n".join(lines))
    return path
