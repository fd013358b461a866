"""benchmarks/planner.py: one tiny run of every row, with a synthetic store for the PSNR column."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from flip_rl.testing.stores import write_synthetic_store

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "planner.py"


def _module():
    spec = importlib.util.spec_from_file_location("planner_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_main_prints_every_row_and_writes_json(tmp_path, capsys):
    write_synthetic_store(tmp_path / "store", tasks=1, episodes_per_task=2, length=10)
    out = tmp_path / "planner.json"
    argv = ["--store", str(tmp_path / "store"), "--sizes", "1x1", "--official-sizes", "1x1", "--steps", "2"]
    argv += [
        "--flop-size",
        "1x1",
        "--repeats",
        "2",
        "--warmup",
        "0",
        "--matmul-size",
        "64",
        "--out",
        str(out),
    ]
    assert _module().main(argv) == 0
    text = capsys.readouterr().out
    assert "load average before:" in text and "load average after:" in text and "torch_threads:" in text
    doc = json.loads(out.read_text())
    names = [r["row"] for r in doc["rows"]]
    assert names[:3] == ["batched planner", "loop planner", "batched planner (compared sampler)"]
    assert any(n.startswith("fp32 matmul") for n in names) and "value call" in names
    for r in doc["rows"]:
        assert len(r["walls"]) == 2 and r["stats"]["min"] <= r["stats"]["median"] <= r["stats"]["max"]
        assert f"| {r['row']} |" in text
    batched = doc["rows"][0]
    assert batched["psnr"] is not None and batched["same_choices_as_loop"] is True
    assert 0.0 < batched["decode_share"] < 1.0
    assert all(0.0 < r["of_peak"] for r in doc["rows"] if "flops" in r)
