"""Damaged clip stores: a rows file of the wrong size is refused on open, naming the file and both sizes; bytes
changed inside a file are found by the per-episode checksums (`flip-rl verify`, ``verify=True`` reads); a
damaged episode is dropped without touching the others and re-annotated from its source."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from annotate_fixture import ANNOTATE, DATA, demo_file

from flip_rl.annotate.pipeline import annotate_hdf5
from flip_rl.cli import main
from flip_rl.data import schema as S
from flip_rl.data.store import ClipStore, StoreDamagedError, StoreError
from flip_rl.testing.stores import write_synthetic_store

PIXELS_FILE = Path("rows/obs/pixels.memmap")


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pristine") / "s"
    write_synthetic_store(path, tasks=2, episodes_per_task=4, length=10)
    return path


@pytest.fixture
def store_path(pristine, tmp_path) -> Path:
    """A fresh copy of the pristine store."""
    return Path(shutil.copytree(pristine, tmp_path / "s"))


def _overwrite(path: Path, offset: int, data: bytes) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)


def _row_bytes(store: ClipStore) -> int:
    m = store.meta
    return len(m["views"]) * 3 * m["image_size"] ** 2


def test_a_truncated_rows_file_is_refused_on_open_naming_the_file_and_both_sizes(store_path):
    file = store_path / PIXELS_FILE
    size = file.stat().st_size
    with open(file, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(StoreError, match=rf"{file}: {size // 2} bytes, expected {size} \(") as e:
        ClipStore.open(store_path)
    assert "flip-rl verify" in str(e.value)
    with open(file, "ab") as f:  # a longer file is refused as well
        f.truncate(size + 7)
    with pytest.raises(StoreError, match=rf"{size + 7} bytes, expected {size}"):
        ClipStore.open(store_path)


def test_changed_bytes_are_found_by_verify_and_by_verifying_reads(store_path):
    store = ClipStore.open(store_path)
    victim = store.episodes[5]
    offset = (victim["start"] + 2) * _row_bytes(store)
    _overwrite(store_path / PIXELS_FILE, offset, b"\xff" * 4096)  # 4 KB in the middle of episode 5
    store = ClipStore.open(store_path)  # sizes are right: it opens
    report = store.verify()
    assert sorted(report.damaged) == [5] and "pixels.memmap" in report.damaged[5][0]
    assert report.checked == 8 and not report.files and not report.ok
    with pytest.raises(StoreDamagedError, match=r"episode\(s\) \[5\] damaged.*pixels.memmap") as e:
        store.episode(5, verify=True)
    assert e.value.episodes == [5]
    assert torch.equal(
        store.episode(4, verify=True)[S.PIXELS], ClipStore.open(store_path).episode(4)[S.PIXELS]
    )
    # verifying samples: every batch that reads episode 5 is refused, batches that do not are returned
    checked = ClipStore.open(store_path, verify=True)
    g = torch.Generator().manual_seed(0)
    with pytest.raises(StoreDamagedError, match=r"\[5\]"):
        for _ in range(20):
            checked.sample(8, split=None, generator=g)
    # the default (unverified) sample does not look; this is what verify=True is for
    assert ClipStore.open(store_path).sample(8, split=None).batch_size == torch.Size([8])


def test_damaged_states_and_language_table_are_always_detected(store_path):
    store = ClipStore.open(store_path)
    rows = store.episode(0)
    rows.set(S.SIM_STATE, torch.rand(rows.batch_size[0], 5, dtype=torch.float64))
    eid = store.add_episode(rows, language="synthetic task 0")
    states = store_path / "states" / f"{eid}.npy"
    data = bytearray(states.read_bytes())
    data[-3] ^= 0x10
    states.write_bytes(bytes(data))
    with pytest.raises(StoreDamagedError, match=rf"states/{eid}.npy: changed"):
        ClipStore.open(store_path).episode(eid)
    assert sorted(ClipStore.open(store_path).verify().damaged) == [eid]
    table = store_path / "language.safetensors"
    raw = bytearray(table.read_bytes())
    raw[-1] ^= 0x01
    table.write_bytes(bytes(raw))
    with pytest.raises(StoreError, match=r"language.safetensors: damaged \(task 1's embedding"):
        ClipStore.open(store_path).sample(4, split=None)


def test_verify_command_lists_damaged_episodes_and_drops_them(store_path, capsys):
    assert main(["verify", str(store_path), "--quiet"]) == 0
    assert "8 episodes checked" in capsys.readouterr().out
    store = ClipStore.open(store_path)
    before = {e: store.episode(e) for e in store.episode_ids()}
    for eid in (2, 6):
        _overwrite(
            store_path / PIXELS_FILE, (store.episodes[eid]["start"] + 1) * _row_bytes(store), b"\0" * 64
        )
    assert main(["verify", str(store_path), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "episode 2 damaged (source synthetic/0/1)" in out and "damaged episodes [2, 6] of 8" in out
    assert main(["verify", str(store_path), "--quiet", "--drop"]) == 1
    assert "dropped [2, 6]; the store now has 6 episodes" in capsys.readouterr().out
    assert main(["verify", str(store_path), "--quiet"]) == 0
    store = ClipStore.open(store_path)
    assert store.episode_ids() == [0, 1, 3, 4, 5, 7] and store.num_frames() == sum(
        before[e].batch_size[0] for e in store.episode_ids()
    )
    for e in store.episode_ids():  # the others are untouched
        assert torch.equal(store.episode(e, verify=True)[S.PIXELS], before[e][S.PIXELS])
    with pytest.raises(StoreError, match="episode 2 .* was dropped"):
        store.episode(2)
    b = store.sample(256, split=None, generator=torch.Generator().manual_seed(0), verify=True)
    assert not set(b[S.EPISODE].tolist()) & {2, 6}
    assert not store.has_source("synthetic/0/1")


def test_verify_a_truncated_store_then_drop_makes_it_open_again(store_path, capsys):
    store = ClipStore.open(store_path)
    last = store.episodes[-1]
    file = store_path / PIXELS_FILE
    with open(file, "r+b") as f:  # cut into the last episode
        f.truncate((last["start"] + 1) * _row_bytes(store))
    assert main(["verify", str(store_path), "--quiet", "--drop"]) == 1
    out = capsys.readouterr().out
    assert f"damaged file: {file}" in out and "damaged episodes [7] of 8" in out
    store = ClipStore.open(store_path)  # sizes are right again
    assert store.episode_ids() == list(range(7)) and store.verify().ok


def test_a_damaged_store_json_is_one_clear_error(store_path, capsys):
    meta = store_path / "store.json"
    text = meta.read_text()
    meta.write_text(text.replace('"length": 10', '"length": 11', 1))  # still valid JSON
    with pytest.raises(StoreError, match=r"store.json: damaged \(its content does not match its checksum\)"):
        ClipStore.open(store_path)
    meta.write_text(text[: len(text) // 2])
    assert main(["verify", str(store_path), "--quiet"]) == 2
    assert "store.json: damaged (not valid JSON" in capsys.readouterr().err


def test_a_dropped_episode_is_re_annotated_from_its_source(tmp_path):
    demos = demo_file(tmp_path / "demo.hdf5")
    path = tmp_path / "store"
    assert annotate_hdf5([demos], path, ANNOTATE, DATA, progress=False).added == 2
    store = ClipStore.open(path)
    reference = store.episode(1)
    _overwrite(path / PIXELS_FILE, (store.episodes[1]["start"] + 1) * _row_bytes(store), b"\x07" * 512)
    report = store.verify()
    assert sorted(report.damaged) == [1]
    assert store.drop_damaged(report) == [1]
    again = annotate_hdf5([demos], path, ANNOTATE, DATA, progress=False)
    assert (again.added, again.skipped) == (1, 1)
    store = ClipStore.open(path)
    assert store.episode_ids() == [0, 2] and store.verify().ok
    readded = store.episode(2, verify=True)
    assert store.episodes[2]["source"] == store.episodes[1]["source"]
    for key in (S.PIXELS, S.FLOW_POINTS, S.ACTION, S.SIM_STATE):
        assert torch.equal(readded.get(key), reference.get(key)), key


def test_a_store_written_before_checksums_opens_and_gets_them_recorded(store_path, capsys):
    """A store.json without any checksum (as flip_rl wrote before) is read; verify lists its episodes as
    unchecked; --record-missing records them, after which damage is found."""
    import json

    meta = store_path / "store.json"
    doc = json.loads(meta.read_text())
    doc.pop("checksum")
    for entry in doc["episodes"] + doc["tasks"]:
        entry.pop("crc32", None)
    meta.write_text(json.dumps(doc, indent=1))
    store = ClipStore.open(store_path)
    assert store.verify().unchecked == list(range(8)) and store.sample(4, split=None).batch_size[0] == 4
    assert main(["verify", str(store_path), "--quiet"]) == 0
    assert "8 episodes have no checksums" in capsys.readouterr().out
    assert main(["verify", str(store_path), "--quiet", "--record-missing"]) == 0
    assert "recorded the checksums of 8 episodes" in capsys.readouterr().out
    store = ClipStore.open(store_path)
    report = store.verify()
    assert report.ok and report.checked == 8 and not report.unchecked
    _overwrite(store_path / PIXELS_FILE, (store.episodes[3]["start"] + 1) * _row_bytes(store), b"\x01" * 99)
    assert sorted(ClipStore.open(store_path).verify().damaged) == [3]
