"""The world model's targets: one record per figure, its baseline, the target and whether it is met.

A record is a plain dict (JSON-able, read back by the run report)::

    {"name": "PSNR", "value": 18.6, "baseline_name": "copy-last", "baseline": 19.6,
     "target": "≥ copy-last + 1.5 dB", "met": False, "unit": " dB"}

Builders, one per kind of target (a NaN figure or baseline is never met):

- :func:`at_least_baseline_plus`: ``value ≥ baseline + margin`` (dynamics PSNR vs copy-last);
- :func:`above_baseline`: ``value > baseline`` (dynamics SSIM vs copy-last);
- :func:`at_most_times_baseline`: ``value ≤ factor × baseline`` (action ADE vs static; best-of-N vs mean sample);
- :func:`at_least_threshold`: ``value ≥ threshold``, the baseline shown beside it (value Spearman vs time,
  ROC-AUC vs chance).

:func:`targets_line` writes one module's records as one line::

    dynamics: PSNR 18.6 dB vs copy-last 19.6 dB (target ≥ copy-last + 1.5 dB: no) | SSIM 0.54 vs ...
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

TargetRecord = dict[str, Any]


def target_record(
    name: str,
    value: float,
    baseline_name: str,
    baseline: float,
    target: str,
    met: bool,
    unit: str = "",
) -> TargetRecord:
    """One target's record; ``unit`` (e.g. ``" dB"``) is only for display."""
    return {
        "name": name,
        "value": float(value),
        "baseline_name": baseline_name,
        "baseline": float(baseline),
        "target": target,
        "met": bool(met),
        "unit": unit,
    }


def _finite(*xs: float) -> bool:
    return all(math.isfinite(float(x)) for x in xs)


def at_least_baseline_plus(
    name: str, value: float, baseline_name: str, baseline: float, margin: float, unit: str = ""
) -> TargetRecord:
    """Met when ``value ≥ baseline + margin`` (both in ``unit``)."""
    met = _finite(value, baseline) and float(value) >= float(baseline) + margin
    target = f"≥ {baseline_name} + {margin:g}{unit}"
    return target_record(name, value, baseline_name, baseline, target, met, unit)


def above_baseline(
    name: str, value: float, baseline_name: str, baseline: float, unit: str = ""
) -> TargetRecord:
    """Met when ``value > baseline``."""
    met = _finite(value, baseline) and float(value) > float(baseline)
    return target_record(name, value, baseline_name, baseline, f"> {baseline_name}", met, unit)


def at_most_times_baseline(
    name: str, value: float, baseline_name: str, baseline: float, factor: float, unit: str = ""
) -> TargetRecord:
    """Met when ``value ≤ factor × baseline`` (an error figure: lower is better)."""
    met = _finite(value, baseline) and float(value) <= factor * float(baseline)
    target = f"≤ {factor:g} × {baseline_name}"
    return target_record(name, value, baseline_name, baseline, target, met, unit)


def at_least_threshold(
    name: str, value: float, baseline_name: str, baseline: float, threshold: float, unit: str = ""
) -> TargetRecord:
    """Met when ``value ≥ threshold``; ``baseline`` is what the figure is read against (not compared)."""
    met = _finite(value) and float(value) >= threshold
    return target_record(name, value, baseline_name, baseline, f"≥ {threshold:g}{unit}", met, unit)


def format_number(x: float) -> str:
    """``18.6``, ``0.54``; ``n/a`` for NaN."""
    x = float(x)
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}"


def format_target(record: TargetRecord) -> str:
    """``PSNR 18.6 dB vs copy-last 19.6 dB (target ≥ copy-last + 1.5 dB: no)``."""
    unit = record.get("unit", "")

    def shown(x: float) -> str:
        return format_number(x) + (unit if math.isfinite(float(x)) else "")

    return (
        f"{record['name']} {shown(record['value'])} vs {record['baseline_name']} {shown(record['baseline'])} "
        f"(target {record['target']}: {'yes' if record['met'] else 'no'})"
    )


def targets_line(module: str, records: Sequence[TargetRecord]) -> str:
    """One module's records on one line: ``module: <target> | <target> | ...``."""
    if not records:
        return f"{module}: no target figures"
    return f"{module}: " + " | ".join(format_target(r) for r in records)
