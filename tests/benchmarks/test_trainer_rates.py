"""benchmarks/trainer_rates.py: its pure helpers (no timing is asserted) and one tiny end-to-end run."""

from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path

import pytest

from flip_rl.testing.stores import write_synthetic_store

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "trainer_rates.py"


@functools.cache
def _module():
    spec = importlib.util.spec_from_file_location("trainer_rates_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def test_spread_is_median_min_max():
    rates = _module()
    assert rates.spread([3.0, 1.0, 2.0, 10.0, 4.0]) == (3.0, 1.0, 10.0)
    assert rates.spread([2.0, 4.0]) == (3.0, 2.0, 4.0)
    with pytest.raises(ValueError):
        rates.spread([])


def test_scaled_batch_and_ratio_verdict():
    rates = _module()
    assert rates.scaled_batch(64, 0.0625) == 4
    assert rates.scaled_batch(16, 0.01) == 1
    assert rates.ratio_verdict(100.0, 10.0) == (10.0, "ok")
    ratio, verdict = rates.ratio_verdict(50.0, 10.0)
    assert ratio == 5.0 and verdict.startswith("below")


def test_time_windows_counts_units_per_window():
    rates = _module()
    calls = []

    def run() -> int:
        calls.append(1)
        return 3

    out = rates.time_windows(run, 4)
    assert len(out) == 4 and len(calls) == 4 and all(r > 0 for r in out)


def test_main_prints_a_row_per_trainer(capsys):
    rates = _module()
    argv = [
        "--synthetic",
        "--trainers",
        "action",
        "policy",
        "--windows",
        "1",
        "--steps",
        "1",
        "--warmup",
        "0",
    ]
    argv += ["--sampler-seconds", "0", "--episodes-per-task", "2", "--length", "10", "--batch-scale", "0.25"]
    argv += ["action.hidden=16", "policy.hidden=16", "policy.unet_channels=[8,16]", "policy.unet_cond=16"]
    assert rates.main(argv) == 0
    out = capsys.readouterr().out
    assert "| action | tiny | 4 (preset 16) |" in out
    assert "| policy | tiny | 4 (preset 16) |" in out
    assert "batch scaled ×0.25" in out and "machine: " in out and "load average" in out


def test_main_reads_a_recipe_run_directory(tmp_path, capsys):
    write_synthetic_store(tmp_path / "run" / "store", episodes_per_task=2, length=10)
    argv = ["--store", str(tmp_path / "run"), "--trainers", "value", "--windows", "1", "--steps", "1"]
    argv += ["--warmup", "0", "--sampler-seconds", "0", "value.conv_channels=[4,8]", "value.frame_dim=16"]
    assert _module().main(argv) == 0
    out = capsys.readouterr().out
    assert "| value | tiny | 16 |" in out and "`LIVSubtrajectorySampler.sample`" in out
