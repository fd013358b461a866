"""SIGKILL inside an atomic HDF5 append (the write path of `flip-rl collect`, without LIBERO): the file keeps
its complete episodes, the temporary copy is never listed as data, and appending goes on after clean-up.
(The same through a real `collect` run: tests/rollouts/test_demos_faults.py.)"""

from __future__ import annotations

from pathlib import Path

from hdf5_append_kill_worker import episode, header

from flip_rl.annotate.pipeline import hdf5_files
from flip_rl.data.hdf5 import _expand, append_libero_hdf5, load_episodes, validate_libero_hdf5
from flip_rl.io import remove_stale_temporaries

WORKER = Path(__file__).with_name("hdf5_append_kill_worker.py")


def test_killed_append_keeps_the_file_complete(tmp_path, kill_at_marker):
    out = tmp_path / "demos"
    path, marker = out / "task_demo.hdf5", tmp_path / "marker"
    kill_at_marker([WORKER, path, marker], marker, tmp_path / "log", timeout=120.0)

    s = validate_libero_hdf5(path)
    assert s.demos == ["demo_0", "demo_1"] and s.num_samples == [5, 6]  # the third append never happened
    assert [rows.batch_size[0] for _, rows in load_episodes(path)] == [5, 6]
    temps = list(out.glob(f".{path.name}.*.tmp"))
    assert len(temps) == 1  # the killed append's copy (holding 3 demos, never renamed)
    assert _expand([str(out)]) == [path] and hdf5_files([out]) == [path]

    assert remove_stale_temporaries(path) == temps and not temps[0].exists()
    append_libero_hdf5(path, [episode(7, 2)], header())
    assert validate_libero_hdf5(path).num_samples == [5, 6, 7]
