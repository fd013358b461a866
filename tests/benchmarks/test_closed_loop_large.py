"""benchmarks/closed_loop_large.py: the job graph of the cpu_hour run and its lane scheduler."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "closed_loop_large.py"


def _module():
    spec = importlib.util.spec_from_file_location("closed_loop_large", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["closed_loop_large"] = module  # dataclasses resolve the module by name
    spec.loader.exec_module(module)
    return module


def _args(m, tmp_path, *extra):
    argv = [
        "--root",
        str(tmp_path),
        "--demos",
        "D",
        "--store",
        "S",
        "--ae-store",
        "A",
        "--max-init-states",
        "2",
    ]
    return m.make_parser().parse_args([*argv, *extra])


def test_job_graph_orders_and_links_the_stages(tmp_path):
    m = _module()
    jobs = {j.name: j for j in m.build_jobs(_args(m, tmp_path))}
    names = list(jobs)
    assert names[:2] == ["annotate", "autoencoder"]
    # world-model modules and policies alternate, the slowest policy (fv) first
    assert names[2:8] == ["action", "policy_fv", "dynamics", "policy_f", "value", "policy_dp"]
    assert jobs["dynamics"].deps == ["annotate", "autoencoder"] and jobs["policy_dp"].deps == ["annotate"]
    # evaluations interleave the variants init state by init state, and only planners wait for the world model
    evals = [n for n in names if n.startswith("eval_")]
    assert evals == ["eval_dp_40", "eval_f_40", "eval_fv_40", "eval_dp_41", "eval_f_41", "eval_fv_41"]
    assert jobs["eval_dp_40"].deps == ["policy_dp"]
    assert set(jobs["eval_fv_41"].deps) == {"policy_fv", "action", "dynamics", "value"}
    argv = jobs["eval_f_41"].argv
    assert "eval.init_state_offset=41" in argv and argv[argv.index("--preset") + 1] == "cpu_hour"
    assert argv[argv.index("--ckpt") + 1] == str(tmp_path / "f" / "policy" / "ckpt")


def _touch_job(m, name, out: Path, deps=(), fail=False, is_eval=False, sleep=0.0):
    code = (
        "import sys, time, pathlib; "
        f"p = pathlib.Path({str(out)!r}); p.mkdir(exist_ok=True); "
        f"(p / '{name}.start').write_text(repr(time.time())); time.sleep({sleep}); "
        f"(p / '{name}.end').write_text(repr(time.time())); sys.exit({1 if fail else 0})"
    )
    return m.Job(name, [sys.executable, "-c", code], list(deps), is_eval=is_eval)


def test_scheduler_respects_dependencies_lanes_failures_and_reruns(tmp_path):
    m = _module()
    (tmp_path / "logs").mkdir()
    out = tmp_path / "marks"
    jobs = [
        _touch_job(m, "a", out, sleep=0.3),
        _touch_job(m, "b", out, sleep=0.3),
        _touch_job(m, "c", out, deps=["a"]),
        _touch_job(m, "bad", out, fail=True),
        _touch_job(m, "after_bad", out, deps=["bad"]),
    ]
    done = m.run(jobs, tmp_path, lanes=2, deadline_s=600)
    assert set(done) == {"a", "b", "c"}
    t = {p.name: float(p.read_text()) for p in out.iterdir()}
    assert t["c.start"] >= t["a.end"]  # a dependency finishes first
    assert not (out / "after_bad.start").exists()  # a failed job blocks the jobs that wait for it
    # never more than two at a time: a third job started only after one of a and b ended
    firsts = sorted(["a", "b", "bad"], key=lambda n: t[f"{n}.start"])
    assert t[f"{firsts[2]}.start"] >= min(t[f"{firsts[0]}.end"], t[f"{firsts[1]}.end"])
    state = json.loads((tmp_path / "jobs.json").read_text())
    assert state["bad"]["rc"] == 1 and state["a"]["rc"] == 0
    # a rerun skips what finished and retries what failed (now fixed)
    for p in out.iterdir():
        p.unlink()
    jobs[3] = _touch_job(m, "bad", out)
    done = m.run(jobs, tmp_path, lanes=2, deadline_s=600)
    assert sorted(p.name for p in out.iterdir()) == [
        "after_bad.end",
        "after_bad.start",
        "bad.end",
        "bad.start",
    ]
    assert set(done) == {"a", "b", "c", "bad", "after_bad"}


def test_no_evaluation_starts_after_the_deadline(tmp_path):
    m = _module()
    (tmp_path / "logs").mkdir()
    out = tmp_path / "marks"
    jobs = [_touch_job(m, "train", out), _touch_job(m, "eval", out, deps=["train"], is_eval=True)]
    done = m.run(jobs, tmp_path, lanes=1, deadline_s=0.0)
    assert set(done) == {"train"} and not (out / "eval.start").exists()
