"""Target records: met / not met on known numbers, NaN never met, and the one-line format."""

from __future__ import annotations

import math

from flip_rl.metrics.targets import (
    above_baseline,
    at_least_baseline_plus,
    at_least_threshold,
    at_most_times_baseline,
    format_number,
    target_record,
    targets_line,
)

FIELDS = {"name", "value", "baseline_name", "baseline", "target", "met", "unit"}


def test_at_least_baseline_plus():
    assert at_least_baseline_plus("PSNR", 21.1, "copy-last", 19.6, 1.5, " dB")["met"]
    assert not at_least_baseline_plus("PSNR", 21.0, "copy-last", 19.6, 1.5, " dB")["met"]
    rec = at_least_baseline_plus("PSNR", 18.6, "copy-last", 19.6, 1.5, " dB")
    assert set(rec) == FIELDS and not rec["met"] and rec["target"] == "≥ copy-last + 1.5 dB"


def test_above_baseline_is_strict():
    assert above_baseline("SSIM", 0.59, "copy-last", 0.58)["met"]
    assert not above_baseline("SSIM", 0.58, "copy-last", 0.58)["met"]
    assert above_baseline("SSIM", 0.5, "copy-last", 0.6)["target"] == "> copy-last"


def test_at_most_times_baseline():
    assert at_most_times_baseline("ADE(moving)", 3.5, "static", 5.0, 0.7)["met"]  # 3.5 = 0.7 × 5
    assert not at_most_times_baseline("ADE(moving)", 3.6, "static", 5.0, 0.7)["met"]
    assert at_most_times_baseline("ADE", 1.0, "static", 2.0, 0.7)["target"] == "≤ 0.7 × static"


def test_at_least_threshold_ignores_the_baseline():
    assert at_least_threshold("Spearman with time", 0.8, "time", 1.0, 0.8)["met"]
    assert not at_least_threshold("Spearman with time", 0.79, "time", 1.0, 0.8)["met"]
    assert at_least_threshold("ROC-AUC", 0.95, "chance", 0.5, 0.9)["target"] == "≥ 0.9"


def test_nan_is_never_met():
    nan = math.nan
    assert not at_least_baseline_plus("PSNR", nan, "copy-last", 19.6, 1.5)["met"]
    assert not above_baseline("SSIM", 0.6, "copy-last", nan)["met"]
    assert not at_most_times_baseline("ADE", nan, "mean sample", 2.0, 0.9)["met"]
    assert not at_least_threshold("Spearman", nan, "time", 1.0, 0.8)["met"]


def test_one_line_format():
    records = [
        at_least_baseline_plus("PSNR", 18.63, "copy-last", 19.61, 1.5, " dB"),
        above_baseline("SSIM", 0.541, "copy-last", 0.583),
    ]
    assert targets_line("dynamics", records) == (
        "dynamics: PSNR 18.6 dB vs copy-last 19.6 dB (target ≥ copy-last + 1.5 dB: no) | "
        "SSIM 0.54 vs copy-last 0.58 (target > copy-last: no)"
    )
    met = target_record("Spearman with time", 0.91, "time", 1.0, "≥ 0.8", True)
    assert targets_line("value", [met]) == "value: Spearman with time 0.91 vs time 1.00 (target ≥ 0.8: yes)"
    assert targets_line("action", []) == "action: no target figures"
    no_moving = at_most_times_baseline("ADE(moving)", math.nan, "static", math.nan, 0.7, " px")
    assert (
        targets_line("action", [no_moving])
        == "action: ADE(moving) n/a vs static n/a (target ≤ 0.7 × static: no)"
    )
    assert format_number(math.nan) == "n/a" and format_number(3.14159) == "3.14"
