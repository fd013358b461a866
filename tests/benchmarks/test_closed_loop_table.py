"""benchmarks/closed_loop_table.py: pools the episodes of several closed-loop runs per variant and task."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "closed_loop_table.py"


def _module():
    spec = importlib.util.spec_from_file_location("closed_loop_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _episode(init: int, success: bool, planning: float) -> dict:
    return {
        "init_state": init,
        "success": success,
        "length": 80 if success else 400,
        "planning_seconds": planning,
        "control_seconds": 1.0,
        "env_seconds": 40.0,
        "seconds": 41.0 + planning,
    }


def _run(path: Path, init: int, successes: tuple[bool, bool], planning: float) -> None:
    path.mkdir(parents=True)
    per_episode = {
        "libero_10/0": [_episode(init, successes[0], planning)],
        "libero_10/1": [_episode(init, successes[1], planning)],
    }
    doc = {"variant": "f", "n_action_steps": 8, "per_episode": per_episode}
    (path / "closed_loop.json").write_text(json.dumps(doc))


def test_runs_are_pooled_per_task(tmp_path):
    _run(tmp_path / "f40", 40, (True, False), planning=10.0)
    _run(tmp_path / "f41", 41, (False, False), planning=10.0)
    _run(tmp_path / "dp40", 40, (False, False), planning=0.0)
    text = _module().table(
        {"f": [str(tmp_path / "f40"), str(tmp_path / "f41")], "dp": [str(tmp_path / "dp40")], "v": []}
    )
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()[2:]}
    f_cells = rows["f"].split(" | ")
    assert f_cells[1].startswith("1/2 = 50 %") and f_cells[2].startswith("0/2 = 0 %")
    assert f_cells[3].startswith("1/4 = 25 %") and f_cells[4] == "40,41"
    # 40 / 1 / 10 / 400 steps in 4 episodes: 3 x 50 + 10 = 160 plans, 40 s of planning
    assert f_cells[6] == f"{40 / 160:.2f}"
    assert "no planner" in rows["dp"] and "not run" in rows["v"]
    assert all(line.count("|") == text.splitlines()[0].count("|") for line in text.splitlines())
