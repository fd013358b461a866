"""benchmarks/closed_loop_table.py: pools the episodes of several closed-loop runs per row and task."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from flip_rl.evaluation.closed_loop import EPISODES_FILE, open_episode_log, wilson_interval

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "closed_loop_table.py"


def _module():
    spec = importlib.util.spec_from_file_location("closed_loop_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _episode(init: int, success: bool, planning: float, task: str | None = None) -> dict:
    out = {
        "init_state": init,
        "success": success,
        "length": 80 if success else 400,
        "planning_seconds": planning,
        "control_seconds": 1.0,
        "env_seconds": 40.0,
        "seconds": 41.0 + planning,
    }
    if task is not None:
        out["task"] = task
    return out


def _run(path: Path, init: int, successes: tuple[bool, bool], planning: float) -> None:
    path.mkdir(parents=True)
    per_episode = {
        "libero_10/0": [_episode(init, successes[0], planning)],
        "libero_10/1": [_episode(init, successes[1], planning)],
    }
    doc = {"variant": "f", "n_action_steps": 8, "per_episode": per_episode}
    (path / "closed_loop.json").write_text(json.dumps(doc))


def _jsonl_run(path: Path, episodes: list[dict], **setting) -> None:
    setting = {"variant": "fv", "n_action_steps": 8, "init_state_offset": 0, **setting}
    open_episode_log(path / EPISODES_FILE, setting)
    with open(path / EPISODES_FILE, "a") as f:
        for e in episodes:
            f.write(json.dumps(e) + "\n")
        f.write('{"task": "libero_10/5", "init_st')  # a record a kill cut short: not an episode


def _rows(text: str) -> dict[str, list[str]]:
    lines = [line for line in text.splitlines() if line.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = dict(zip(head, cells, strict=True))
    return rows


def test_runs_are_pooled_per_task(tmp_path):
    _run(tmp_path / "f40", 40, (True, False), planning=10.0)
    _run(tmp_path / "f41", 41, (False, False), planning=10.0)
    _run(tmp_path / "dp40", 40, (False, False), planning=0.0)
    text = _module().table(
        {"f": [str(tmp_path / "f40"), str(tmp_path / "f41")], "dp": [str(tmp_path / "dp40")], "v": []}
    )
    rows = _rows(text)
    f = rows["f"]
    assert f["libero_10/0 success [95% CI]"].startswith("1/2 = 50 %")
    assert f["libero_10/1 success [95% CI]"].startswith("0/2 = 0 %")
    assert (f["episodes"], f["successes"], f["success rate"]) == ("4", "1", "25 %")
    lo, hi = wilson_interval(1, 4)  # 4.6 % and 69.9 %
    assert f["95% CI"] == f"[{100 * lo:.0f}, {100 * hi:.0f}] %" == "[5, 70] %"
    assert f["init states"] == "40-41" and f["mean length"] == f"{(80 + 3 * 400) / 4:.0f}"
    # 40 / 1 / 10 / 400 steps in 4 episodes: 3 x 50 + 10 = 160 plans, 40 s of planning
    assert f["s per plan"] == f"{40 / 160:.2f}"
    # 4 episodes of 51 s: 10 s planning, 1 s control, 40 s simulator each
    assert f["time planning / control / simulator"] == "20 / 2 / 78 %"
    assert f["simulator ms/step"] == f"{1000 * 160 / 1280:.0f}"
    assert rows["dp"]["s per plan"] == "no planner" and rows["dp"]["95% CI"] == "[0, 66] %"
    assert set(rows["v"].values()) == {"v", "not run"}
    assert all(line.count("|") == text.splitlines()[0].count("|") for line in text.splitlines() if line)


def test_episode_logs_are_read_and_preferred(tmp_path):
    first = [_episode(i, i % 3 == 0, 2.0, "libero_10/5") for i in range(10)]
    _jsonl_run(tmp_path / "off0", first)
    # a finished run: its closed_loop.json pools fewer episodes than its log holds; the log is read
    (tmp_path / "off0" / "closed_loop.json").write_text(
        json.dumps({"per_episode": {"libero_10/5": first[:2]}})
    )
    second = [_episode(i, False, 2.0, "libero_10/5") for i in range(10, 20)]
    _jsonl_run(tmp_path / "off10", second, init_state_offset=10)  # an interrupted run: no closed_loop.json
    module = _module()
    per_task, headers = module.load_runs([str(tmp_path / "off0"), str(tmp_path / "off10" / EPISODES_FILE)])
    assert [r["init_state"] for r in per_task["libero_10/5"]] == list(range(20))
    assert [h["init_state_offset"] for h in headers] == [0, 10]
    rows = _rows(module.table({"fv": [str(tmp_path / "off0"), str(tmp_path / "off10")]}))
    fv = rows["fv"]
    assert (fv["episodes"], fv["successes"], fv["init states"]) == ("20", "4", "0-19")
    lo, hi = wilson_interval(4, 20)
    assert fv["95% CI"] == f"[{100 * lo:.0f}, {100 * hi:.0f}] %" and lo == pytest.approx(0.0807, abs=1e-3)
    assert fv["libero_10/5 success [95% CI]"] == f"4/20 = 20 % [{100 * lo:.0f}, {100 * hi:.0f}]"


def test_runs_of_different_settings_are_named_in_a_note(tmp_path):
    _jsonl_run(tmp_path / "a", [_episode(0, True, 1.0, "libero_10/5")], policy_weights_crc32=1)
    _jsonl_run(tmp_path / "b", [_episode(1, True, 1.0, "libero_10/5")], policy_weights_crc32=2)
    text = _module().table({"fv": [str(tmp_path / "a"), str(tmp_path / "b")]})
    assert "- fv: its runs differ in policy_weights_crc32" in text
    assert _rows(text)["fv"]["episodes"] == "2"


def test_main_writes_the_table(tmp_path, capsys):
    _run(tmp_path / "dp", 0, (True, True), planning=0.0)
    out = tmp_path / "table.md"
    assert _module().main(["--run", "dp", str(tmp_path / "dp"), "--out", str(out)]) == 0
    assert out.read_text() == capsys.readouterr().out.rstrip("\n") + "\n"
    assert _rows(out.read_text())["dp"]["success rate"] == "100 %"
