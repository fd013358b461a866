"""SIGKILL `annotate_hdf5` just before a store commit (an episode's, a growth's): the store reopens with its
committed episodes only, and a rerun completes it to the same content as an uninterrupted run."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from annotate_kill_worker import CFG, DATA, write_inputs

from flip_rl.annotate.pipeline import annotate_hdf5
from flip_rl.data import schema as S
from flip_rl.data.store import ClipStore

WORKER = Path(__file__).with_name("annotate_kill_worker.py")
KEYS = (S.PIXELS, S.FLOW_POINTS, S.FLOW_VISIBLE, S.ACTION, S.PROPRIO, S.TASK_INDEX, S.SIM_STATE)


def _assert_same_episodes(a: ClipStore, b: ClipStore, episodes) -> None:
    for e in episodes:
        ra, rb = a.episode(e), b.episode(e)
        for key in KEYS:
            assert torch.equal(ra.get(key), rb.get(key)), (e, key)


@pytest.mark.parametrize("moment", ["grow_commit", "episode_commit"])
def test_killed_annotation_keeps_committed_episodes_and_resumes(tmp_path, moment, one_thread, kill_at_marker):
    inputs = tmp_path / "demos"
    inputs.mkdir()
    first, _ = write_inputs(inputs)
    reference = tmp_path / "reference"
    annotate_hdf5([inputs], reference, CFG, DATA, progress=False)
    ref = ClipStore.open(reference)
    assert len(ref.episodes) == 4 and len(ref.tasks) == 2

    # a store of the first file only (capacity: its frames), then a run over both files, killed
    store_path = tmp_path / "store"
    annotate_hdf5([first], store_path, CFG, DATA, progress=False)
    marker, log = store_path.parent / f"{moment}.marker", store_path.parent / f"{moment}.log"
    kill_at_marker([WORKER, store_path, marker, moment, inputs], marker, log, timeout=180.0)

    store = ClipStore.open(store_path)
    committed = 3 if moment == "episode_commit" else 2
    assert committed - 1 <= len(store.episodes) <= committed  # the episode in progress is not visible
    n = len(store.episodes)
    assert len(store) == sum(e["length"] for e in store.episodes) == ref.episodes[n]["start"]
    assert len(store.tasks) == len({e["task_index"] for e in store.episodes})
    assert store.language_table.shape[0] == len(store.tasks)
    _assert_same_episodes(store, ref, range(n))
    assert store.sample(4, split="train").batch_size == torch.Size([4])

    # the rerun adds the missing episodes only; the store ends as an uninterrupted run's
    report = annotate_hdf5([inputs], store_path, CFG, DATA, progress=False)
    assert (report.added, report.skipped) == (4 - n, n)
    store = ClipStore.open(store_path)
    assert [e["source"] for e in store.episodes] == [e["source"] for e in ref.episodes]
    assert [e["split"] for e in store.episodes] == [e["split"] for e in ref.episodes]
    assert store.tasks == ref.tasks
    assert torch.equal(store.language_table, ref.language_table)
    _assert_same_episodes(store, ref, range(4))
    rows_dirs = sorted(p.name for p in store_path.iterdir() if p.name.startswith("rows"))
    assert rows_dirs == [store.rows_dir.name]  # no stale copy of the rows left


def test_a_store_killed_while_growing_keeps_its_rows(tmp_path, monkeypatch):
    """In-process: the growth's commit (store.json rewrite) fails; the store still opens on its old rows."""
    from flip_rl.data import store as store_mod
    from flip_rl.testing.stores import synthetic_episode, write_synthetic_store

    store = write_synthetic_store(tmp_path / "s", tasks=1, episodes_per_task=2, length=6)
    before = [store.episode(e) for e in store.episode_ids()]
    real = store_mod.write_text_atomic

    def fail_on_growth(path, text):
        if '"rows_dir"' in text:
            raise KeyboardInterrupt("killed")
        real(path, text)

    monkeypatch.setattr(store_mod, "write_text_atomic", fail_on_growth)
    rows = synthetic_episode(200, image_size=32, grid=4, horizon=4)  # more than the capacity
    with pytest.raises(KeyboardInterrupt):
        store.add_episode(rows, language="synthetic task 0")
    monkeypatch.setattr(store_mod, "write_text_atomic", real)
    reopened = ClipStore.open(tmp_path / "s")
    assert reopened.rows_dir.name == "rows" and len(reopened.episodes) == 2
    for e, rows_before in enumerate(before):
        assert torch.equal(reopened.episode(e).get(S.PIXELS), rows_before.get(S.PIXELS))
    eid = reopened.add_episode(rows, language="synthetic task 0")  # grows again, cleanly
    assert reopened.rows_dir.name != "rows" and not (tmp_path / "s" / "rows").exists()
    assert torch.equal(ClipStore.open(tmp_path / "s").episode(eid).get(S.PIXELS), rows.get(S.PIXELS))
