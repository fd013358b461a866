"""Fuzz: random damage to a clip store's own files (store.json, the rows files, the states, the language table,
the rows' metadata) is either refused with a StoreError or harmless; nothing damaged is read as data.

Each example copies one valid store and applies one to three random corruptions: bytes flipped or overwritten,
a file cut short, lengthened or deleted, a store.json field edited (valid JSON, checksum left as it was).
Then the store is opened, verified and read with ``verify=True``: every episode either reads back exactly as
written or is reported damaged, and every sample equals the undamaged store's sample with the same seed.
Kept to a few seconds: few examples, no deadline.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from flip_rl.data import schema as S
from flip_rl.data.store import ClipStore, StoreDamagedError, StoreError
from flip_rl.testing.stores import write_synthetic_store

KEYS = (S.PIXELS, S.PROPRIO, S.FLOW_POINTS, S.FLOW_VISIBLE, S.ACTION, S.ACTION_MASK, S.EPISODE, S.STEP)
KEYS += (S.TASK_INDEX, S.DONE, S.SUCCESS, S.SIM_STATE)


@pytest.fixture(scope="module")
def pristine():
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "pristine"
        store = write_synthetic_store(path, tasks=2, episodes_per_task=2, length=5, image_size=16, grid=2)
        g = torch.Generator().manual_seed(3)
        rows = store.episode(0)
        rows.set(S.SIM_STATE, torch.rand(rows.batch_size[0], 6, generator=g, dtype=torch.float64))
        store.add_episode(rows, language="synthetic task 1", source="with states")
        store = ClipStore.open(path)
        truth = {e: store.episode(e) for e in store.episode_ids()}
        files = sorted(
            str(p.relative_to(path)) for p in path.rglob("*") if p.is_file() and p.name != "writer.lock"
        )
        yield path, truth, store.language_table.clone(), files, Path(d)


# -- corruptions: each takes (store path, the files' names) and edits one file ----------------------------
def _target(path: Path, files: list[str], which: int) -> Path | None:
    f = path / files[which % len(files)]
    return f if f.exists() else None  # (an earlier corruption may have deleted it)


def flip(which: int, where: float, mask: int):
    def apply(path: Path, files: list[str]) -> None:
        f = _target(path, files, which)
        if f is None:
            return
        raw = bytearray(f.read_bytes())
        if raw:
            raw[min(int(where * len(raw)), len(raw) - 1)] ^= mask
            f.write_bytes(bytes(raw))

    return apply


def overwrite(which: int, where: float, data: bytes):
    def apply(path: Path, files: list[str]) -> None:
        f = _target(path, files, which)
        if f is None:
            return
        size = f.stat().st_size
        with open(f, "r+b") as fh:
            fh.seek(int(where * size))
            fh.write(data[: max(size - int(where * size), 0)])

    return apply


def resize(which: int, fraction: float):
    def apply(path: Path, files: list[str]) -> None:
        f = _target(path, files, which)
        if f is None:
            return
        with open(f, "r+b") as fh:
            fh.truncate(int(f.stat().st_size * fraction))

    return apply


def delete(which: int):
    def apply(path: Path, files: list[str]) -> None:
        (path / files[which % len(files)]).unlink(missing_ok=True)

    return apply


def edit_json(field: str, episode: int, value):
    """A valid store.json with one field changed (its checksum not updated, as a hand edit would)."""

    def apply(path: Path, files: list[str]) -> None:
        try:
            doc = json.loads((path / "store.json").read_text())
        except (OSError, ValueError):  # an earlier corruption already broke or removed it
            return
        if field in ("num_rows", "capacity"):
            doc[field] = value
        elif field == "drop_checksum":
            doc.pop("checksum", None)
        else:
            doc["episodes"][episode % len(doc["episodes"])][field] = value
        (path / "store.json").write_text(json.dumps(doc, indent=1))

    return apply


def _store_json(files: list[str]) -> int:
    return files.index("store.json")


INDEX = st.integers(0, 10_000)
FRACTION = st.floats(0.0, 1.0)
CORRUPTION = st.one_of(
    st.builds(flip, INDEX, FRACTION, st.sampled_from([0x01, 0x10, 0x80, 0xFF])),
    st.builds(overwrite, INDEX, FRACTION, st.binary(min_size=1, max_size=64)),
    st.builds(resize, INDEX, st.sampled_from([0.0, 0.3, 0.5, 0.99, 1.01, 2.0])),
    st.builds(delete, INDEX),
    st.builds(
        edit_json,
        st.sampled_from(["start", "length", "task_index", "split", "episode", "num_rows", "capacity"]),
        st.integers(0, 4),
        st.sampled_from([0, 1, 3, 7, 1000, -1, "val", "train", None]),
    ),
    st.builds(edit_json, st.just("drop_checksum"), st.just(0), st.just(None)),
)
# store.json is hit far more often than its 1 in ~25 share of the files
JSON_DAMAGE = st.builds(
    lambda kind, where, mask: lambda p, f: flip(_store_json(f), where, mask)(p, f),
    st.just(0),
    FRACTION,
    st.sampled_from([0x01, 0x02, 0x20, 0x80]),
)


@settings(
    max_examples=100,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    corruptions=st.lists(st.one_of(CORRUPTION, CORRUPTION, CORRUPTION, JSON_DAMAGE), min_size=1, max_size=3)
)
def test_damage_is_refused_or_harmless_never_read_as_data(pristine, corruptions):
    src, truth, table, files, tmp = pristine
    path = tmp / "damaged"
    shutil.rmtree(path, ignore_errors=True)
    shutil.copytree(src, path)
    for c in corruptions:
        c(path, files)
    try:
        store = ClipStore.open(path)
        report = store.verify()
        assert set(store.episode_ids()) == set(truth)
        for eid in store.episode_ids():
            if eid in report.damaged:
                with pytest.raises(StoreDamagedError):
                    store.episode(eid, verify=True)
                continue
            rows = store.episode(eid, verify=True)
            for key in KEYS:
                if key in truth[eid].keys(True):
                    assert torch.equal(rows.get(key), truth[eid].get(key)), (eid, key, "read as data")
        assert torch.equal(store.language_table, table)
        event("damaged episodes found by verify" if report.damaged else "harmless")
        if not report.damaged:
            reference = ClipStore.open(src).sample(16, split=None, generator=torch.Generator().manual_seed(1))
            got = store.sample(16, split=None, generator=torch.Generator().manual_seed(1), verify=True)
            assert (got == reference).all(), "a sample of the damaged store differs"
    except StoreError as e:
        event("refused: " + ("store.json" if "store.json" in str(e) else type(e).__name__))
        text = str(e)
        assert str(path) in text and "\n" not in text, text  # one line naming the store or its file
