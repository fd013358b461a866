"""flip_rl.evaluation.ladder_table: the acting ladder's rows pooled per task from synthetic episode logs."""

from __future__ import annotations

import json

import pytest

from flip_rl.evaluation.closed_loop import EPISODES_FILE, open_episode_log
from flip_rl.evaluation.ladder_rows import LADDER_ROWS, ordered_rows
from flip_rl.evaluation.ladder_table import ladder_markdown, ladder_summary


def _write_row(path, episodes, cut_short: bool = True):
    """An episode log in ``path`` holding ``episodes`` (and a last line a kill cut short)."""
    open_episode_log(path / EPISODES_FILE, {"variant": "dp", "n_action_steps": 8})
    with open(path / EPISODES_FILE, "a") as f:
        for e in episodes:
            f.write(json.dumps(e) + "\n")
        if cut_short:
            f.write('{"task": "libero_10/0", "init_st')


def _episode(task: str, init: int, success: bool, length: int, planning=0.0, control=1.0, env=3.0):
    return {
        "task": task,
        "init_state": init,
        "success": success,
        "length": length,
        "planning_seconds": planning,
        "control_seconds": control,
        "env_seconds": env,
        "seconds": planning + control + env,
    }


@pytest.fixture
def ladder_dir(tmp_path):
    """expert: 20/20 and 7/20 on tasks 0 and 1; dp: 0/20 and 10/20; oracle_fv: no episodes."""
    expert = [_episode("libero_10/0", i, True, 100) for i in range(20)]
    expert += [_episode("libero_10/1", i, i < 7, 300) for i in range(20)]
    _write_row(tmp_path / "expert", expert)
    dp = [_episode("libero_10/0", i, False, 400, control=2.0, env=6.0) for i in range(20)]
    dp += [_episode("libero_10/1", i, i % 2 == 0, 200, control=2.0, env=6.0) for i in range(20)]
    _write_row(tmp_path / "dp", dp)
    return tmp_path


def test_rows_pool_per_task_with_their_wilson_intervals(ladder_dir):
    summary = ladder_summary(ladder_dir, ordered_rows(["dp", "oracle_fv", "expert"]))
    assert summary["tasks"] == ["libero_10/0", "libero_10/1"]
    assert [r["name"] for r in summary["rows"]] == ["expert", "oracle_fv", "dp"]  # the ladder's order
    expert, oracle, dp = summary["rows"]
    t0, t1 = expert["tasks"]["libero_10/0"], expert["tasks"]["libero_10/1"]
    assert (t0["episodes"], t0["successes"], t1["successes"]) == (20, 20, 7)
    # known counts, known Wilson 95 % bounds (z = 1.96)
    assert t0["ci95"] == pytest.approx([0.8389, 1.0], abs=1e-4)
    assert t1["ci95"] == pytest.approx([0.1812, 0.5671], abs=1e-4)
    assert dp["tasks"]["libero_10/0"]["ci95"] == pytest.approx([0.0, 0.1611], abs=1e-4)
    assert dp["tasks"]["libero_10/1"]["ci95"] == pytest.approx([0.2993, 0.7007], abs=1e-4)
    # all tasks pooled: 27/40 and 10/40
    assert (expert["episodes"], expert["successes"]) == (40, 27)
    assert expert["success_rate"] == pytest.approx(27 / 40)
    assert dp["ci95"] == pytest.approx([0.1419, 0.4019], abs=1e-4)
    assert expert["mean_length"] == 200 and dp["mean_length"] == 300
    assert t1["mean_length"] == 300
    assert expert["shares"] == pytest.approx({"planner": 0.0, "policy": 0.25, "simulator": 0.75})
    assert dp["seconds"] == pytest.approx({"planner": 0.0, "policy": 80.0, "simulator": 240.0})
    assert expert["init_states"]["libero_10/1"] == list(range(20))
    assert oracle["episodes"] == 0 and oracle["tasks"] == {}
    assert json.loads(json.dumps(summary)) == summary  # the JSON form


def test_markdown_has_one_line_per_row_in_order(ladder_dir):
    text = ladder_markdown(ladder_summary(ladder_dir, ordered_rows(["expert", "dp", "oracle_fv"])))
    lines = text.splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {
        cells[0]: dict(zip(head, cells, strict=True))
        for cells in ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:])
    }
    assert list(rows) == ["expert", "oracle_fv", "dp"]
    assert rows["expert"]["libero_10/1 success [95% CI]"] == "7/20 = 35 % [18, 57]"
    assert rows["expert"]["all tasks [95% CI]"] == "27/40 = 68 % [52, 80]"
    assert rows["dp"]["time planner / policy / simulator"] == "0 / 25 / 75 %"
    assert rows["dp"]["isolates"] == LADDER_ROWS["dp"].isolates
    assert rows["oracle_fv"]["all tasks [95% CI]"] == "not run"
    assert all(line.count("|") == lines[0].count("|") for line in lines)
