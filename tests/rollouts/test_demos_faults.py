"""SIGKILL `collect_demos` mid-episode and mid-append: the HDF5 files stay complete, temporary files are not
taken for data, and a rerun adds exactly the missing episodes."""

from __future__ import annotations

from pathlib import Path

import h5py
import pytest

from flip_rl.annotate.pipeline import hdf5_files
from flip_rl.data.hdf5 import _expand, load_episodes, validate_libero_hdf5
from flip_rl.rollouts.demos import collect_demos

from .collect_kill_worker import TASK, collect_kwargs, install_fake_success

WORKER = Path(__file__).with_name("collect_kill_worker.py")


def _init_state_ids(path: Path) -> list[int]:
    with h5py.File(path, "r") as f:
        return [int(f["data"][d].attrs["init_state_id"]) for d in sorted(f["data"], key=lambda k: int(k[5:]))]


@pytest.mark.slow  # ~17 s CPU, 31-37 s wall each (the default suite has the cheaper
# tests/data/test_hdf5_faults.py, a kill inside the same atomic append without LIBERO)
@pytest.mark.parametrize("moment", ["mid_write", "mid_episode"])
def test_killed_collection_leaves_complete_files_and_resumes(tmp_path, monkeypatch, moment, kill_at_marker):
    out = tmp_path / "demos"
    demo = out / f"{TASK}_demo.hdf5"
    fails = out / "failures" / f"{TASK}_failures.hdf5"
    marker, log = out.parent / f"{moment}.marker", out.parent / f"{moment}.log"
    kill_at_marker([WORKER, out, marker, moment, 3], marker, log, timeout=240.0)

    # what the kill left: complete files holding complete episodes only (stand-in successes are 4 steps)
    summary = validate_libero_hdf5(demo)
    done = len(summary.demos)
    assert 1 <= done < 3
    with h5py.File(demo, "r") as f:
        assert int(f["data"].attrs["num_demos"]) == done
    for meta, rows in load_episodes(demo):
        assert rows.batch_size[0] == 4 and bool(rows["success"][-1]) and meta["success"]
    validate_libero_hdf5(fails)
    temps = sorted(p.name for p in out.rglob(".*.tmp"))
    if moment == "mid_write":
        assert any(t.startswith(f".{demo.name}.") for t in temps), temps  # killed inside an append
    # temporary copies are never taken for data by `flip-rl import` / `flip-rl annotate`
    assert _expand([str(out)]) == [demo]
    assert hdf5_files([out]) == [demo]

    # the rerun adds exactly the missing episodes; the episode cut short is collected again
    factory = install_fake_success(monkeypatch.setattr)
    collect_demos("libero_10", [0], 3, out=out, **collect_kwargs(factory))
    assert _init_state_ids(demo) == [4, 6, 8]
    assert _init_state_ids(fails) == [3, 5, 7]
    assert len(validate_libero_hdf5(demo).demos) == 3
    assert not list(out.rglob(".*.tmp"))  # the killed run's temporary copies were removed
