"""Clip-store faults: concurrent writers (no lost appends, the lock dies with a SIGKILLed holder), a writer that
waits or refuses, readers that never block, and appends that fail for a full disk or a file-size limit."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from store_writer_worker import episode

from flip_rl.data import schema as S
from flip_rl.data import store as store_mod
from flip_rl.data.store import ClipStore, StoreError
from flip_rl.errors import BusyError

WORKER = Path(__file__).with_name("store_writer_worker.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _new_store(path: Path, capacity: int = 16) -> ClipStore:
    """An empty store of the workers' shape; a small capacity, so appends grow it several times."""
    return ClipStore.create(
        path, image_size=16, views=["view0"], grid=2, horizon=2, language_encoder="hash:16", capacity=capacity
    )


def _start(*args: object, stderr=subprocess.DEVNULL) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(WORKER), *map(str, args)], env=ENV, stdout=subprocess.DEVNULL, stderr=stderr
    )


def _assert_holds(path: Path, expected: dict[str, int]) -> ClipStore:
    """The store holds writer w's episodes w/0 .. w/(n-1) exactly once each, contiguous, equal to what the
    writer appended, and every checksum matches."""
    store = ClipStore.open(path)  # opening checks store.json (contiguity, checksum) and file sizes
    sources = [e["source"] for e in store.episodes]
    want = [f"{w}/{i}" for w, n in expected.items() for i in range(n)]
    assert sorted(sources) == sorted(want), "an episode is missing or stored twice"
    row = 0
    for e in store.episodes:
        assert e["start"] == row
        row += e["length"]
        name, i = e["source"].split("/")
        rows, ref = store.episode(e["episode"], verify=True), episode(name, int(i))
        for key in (S.PIXELS, S.FLOW_POINTS, S.PROPRIO, S.SIM_STATE):
            assert torch.equal(rows.get(key), ref.get(key)), (e["source"], key)
        assert bool((rows.get(S.EPISODE) == e["episode"]).all())
    assert row == len(store)
    assert store.verify().ok
    assert store.sample(8).batch_size == torch.Size([8])
    return store


@pytest.mark.parametrize("writers", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_concurrent_writers_keep_every_episode_exactly_once(tmp_path, writers):
    path = tmp_path / "store"
    _new_store(path)
    procs = [_start(path, "append", f"w{k}", 3, stderr=subprocess.PIPE) for k in range(writers)]
    errors = [p.communicate(timeout=300)[1].decode(errors="replace") for p in procs]
    failed = {
        f"w{k}": err[-2000:]
        for k, (p, err) in enumerate(zip(procs, errors, strict=True))
        if p.returncode != 0
    }
    assert not failed, f"writers exited with an error: {failed}"
    store = _assert_holds(path, {f"w{k}": 3 for k in range(writers)})
    assert len(store.tasks) == writers and store.rows_dir.name != "rows"  # it grew, under the lock


def test_concurrent_writers_into_a_store_none_of_them_found(tmp_path):
    """Two writers creating the same new store (as two `flip-rl annotate` runs would): one creates it, the
    other opens it after waiting; both writers' episodes are kept."""
    path = tmp_path / "new"
    code = (
        "import sys; sys.path.insert(0, sys.argv[2]); from store_writer_worker import episode; "
        "from flip_rl.data.store import ClipStore; "
        "s = ClipStore.open_or_create(sys.argv[1], image_size=16, views=['view0'], grid=2, horizon=2, "
        "language_encoder='hash:16', capacity=8); "
        "[s.add_episode(episode(sys.argv[3], i), language=sys.argv[3], source=f'{sys.argv[3]}/{i}') "
        "for i in range(3)]"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(path), str(WORKER.parent), name], env=ENV)
        for name in ("a", "b")
    ]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    _assert_holds(path, {"a": 3, "b": 3})


@pytest.mark.parametrize("writers", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_a_writer_killed_holding_the_lock_loses_only_its_uncommitted_episode(
    tmp_path, kill_at_marker, writers
):
    """N writers; one is SIGKILLed holding the lock inside its third append. The lock dies with it: the
    others finish, the killed writer's first two episodes stay, its third is not there."""
    path = tmp_path / "store"
    _new_store(path)
    others = [_start(path, "append", f"w{k}", 3) for k in range(1, writers)]
    marker = tmp_path / "marker"
    kill_at_marker([WORKER, path, "append", "w0", 3, marker, 2], marker, tmp_path / "log", timeout=180.0)
    assert [p.wait(timeout=300) for p in others] == [0] * (writers - 1)
    _assert_holds(path, {"w0": 2, **{f"w{k}": 3 for k in range(1, writers)}})
    with ClipStore.writer(path, wait=False):  # free at once: no stale lock
        pass
    store = ClipStore.open(path)
    store.add_episode(episode("w0", 2), language="task of w0", source="w0/2")  # its rerun appends on top
    _assert_holds(path, {f"w{k}": 3 for k in range(writers)})


def _wait_for(cond, what: str, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, f"never happened: {what}"
        time.sleep(0.02)


def test_a_second_writer_waits_saying_for_what_or_refuses_and_readers_never_block(tmp_path):
    path = tmp_path / "store"
    store = _new_store(path)
    store.add_episode(episode("a", 0), language="task a", source="a/0")
    marker, release = tmp_path / "held", tmp_path / "release"
    holder = _start(path, "hold", marker, release)
    try:
        _wait_for(marker.exists, "the holder took the lock")
        # refusing at once: one line naming the store and the holder
        with pytest.raises(
            BusyError, match=rf"clip store {path} is being written by pid {holder.pid} \(test"
        ):
            ClipStore.open(path, wait=False).add_episode(episode("a", 1), language="task a", source="a/1")
        # readers do not take the lock
        reader = ClipStore.open(path)
        assert reader.sample(4, split=None).batch_size == torch.Size([4]) and reader.verify().ok
        # a waiting writer says what it waits for, then appends once the holder is gone
        log = tmp_path / "waiter.log"
        with open(log, "w") as err:
            waiter = _start(path, "append", "b", 1, stderr=err)
        _wait_for(lambda: "waiting for the writer lock" in log.read_text(), "the waiter's message")
        assert f"held by pid {holder.pid} (test holder)" in log.read_text()
        assert waiter.poll() is None  # still waiting
        release.write_text("go")
        assert holder.wait(timeout=60) == 0 and waiter.wait(timeout=120) == 0
    finally:
        release.write_text("go")
        holder.wait(timeout=60)
    assert [e["source"] for e in ClipStore.open(path).episodes] == ["a/0", "b/0"]
    assert len(reader.episode_ids()) == 1 and len(reader.refresh().episode_ids()) == 2


# -- full disk, file-size limit ----------------------------------------------------------------------


def _snapshot(path: Path) -> tuple:
    """What a reader can see of the store: episodes, tasks, rows, and the files besides the rows."""
    store = ClipStore.open(path)
    files = sorted(
        str(p.relative_to(path))
        for p in path.rglob("*")
        if p.is_file() and p.name != "writer.lock" and not p.relative_to(path).parts[0].startswith("rows")
    )
    rows = [store.episode(e, verify=True)[S.PIXELS] for e in store.episode_ids()]
    return (store.episodes, store.tasks, len(store), files, torch.cat(rows).sum().item())


def _filled(path: Path, capacity: int) -> ClipStore:
    store = _new_store(path, capacity=capacity)
    for i in range(3):
        store.add_episode(episode("a", i), language="task a", source=f"a/{i}")
    return store


@pytest.mark.parametrize(
    ("length", "limit", "where"),
    [
        (400, 200_000, "growth"),  # the grown pixels file (800 rows × 768 B) is over the limit
        (4, 60_000, "states"),  # fits the capacity; its states file (4 × 4000 float64) is over the limit
    ],
)
def test_an_append_past_a_file_size_limit_leaves_the_store_as_it_was(tmp_path, length, limit, where):
    path = tmp_path / "store"
    _filled(path, capacity=64)
    before = _snapshot(path)
    proc = subprocess.run(
        [sys.executable, str(WORKER), str(path), "fsize", str(limit), "big", str(length)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 3, proc.stderr[-2000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert (
        len(lines) == 1 and "file-size limit reached" in lines[0] and "the store is unchanged (3" in lines[0]
    )
    assert _snapshot(path) == before
    _assert_holds(path, {"a": 3})
    store = ClipStore.open(path)  # and appending goes on without the limit
    store.add_episode(episode("a", 3), language="task a", source="a/3")
    _assert_holds(path, {"a": 4})


@pytest.mark.parametrize("where", ["reserve", "states", "language", "commit"])
def test_a_full_disk_at_any_write_of_an_append_leaves_the_store_as_it_was(tmp_path, monkeypatch, where):
    path = tmp_path / "store"
    store = _filled(path, capacity=32)
    before = _snapshot(path)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    real_write = store_mod.write_text_atomic
    if where == "reserve":  # the growth's new rows files
        monkeypatch.setattr(store_mod, "reserve_file", full)
    elif where == "states":
        monkeypatch.setattr(store_mod.np, "save", full)
    elif where == "language":  # a new task's embedding table
        monkeypatch.setattr(store_mod, "save_file", full)
    else:  # the episode's commit (the growth before it commits)
        monkeypatch.setattr(
            store_mod,
            "write_text_atomic",
            lambda p, t: full() if Path(p).name == "store.json" and '"b/0"' in t else real_write(p, t),
        )
    rows = episode("b", 0, length=40)  # grows the store
    with pytest.raises(
        StoreError, match=r"no space left on the device.*the store is unchanged|no space left"
    ):
        store.add_episode(rows, language="task b", source="b/0")
    monkeypatch.undo()
    assert _snapshot(path) == before
    grew = ClipStore.open(path).rows_dir.name != "rows"
    assert grew == (where == "commit")  # the growth commits on its own, before the episode's commit
    assert store.episodes == before[0] and len(store) == before[2]  # the object rolled back too
    eid = store.add_episode(rows, language="task b", source="b/0")
    assert eid == 3 and torch.equal(ClipStore.open(path).episode(3, verify=True)[S.PIXELS], rows[S.PIXELS])


def test_readers_keep_reading_while_a_writer_grows_the_store(tmp_path):
    """A reader that mapped the rows keeps its committed view after a growth replaced the rows directory;
    one that had not mapped them yet maps the new directory."""
    path = tmp_path / "store"
    _filled(path, capacity=40)
    mapped, lazy = ClipStore.open(path), ClipStore.open(path)
    before = mapped.sample(8, split=None, generator=torch.Generator().manual_seed(0))
    ClipStore.open(path).add_episode(episode("b", 0, length=100), language="task b", source="b/0")  # grows
    assert not (path / "rows").exists()
    again = mapped.sample(8, split=None, generator=torch.Generator().manual_seed(0))
    assert (again == before).all() and len(mapped.episode_ids()) == 3
    assert lazy.sample(8, split=None).batch_size == torch.Size([8]) and len(lazy.episode_ids()) == 4


@pytest.mark.slow
def test_two_annotate_commands_into_one_new_store_keep_both(tmp_path):
    """The reported case: two `flip-rl annotate` runs started together on two tasks' demo files into the same
    new store. Both exit 0; the store holds both files' episodes."""
    from annotate_fixture import demo_file

    from flip_rl.data.hdf5 import episode_from_rows, libero_header, load_episodes, write_libero_hdf5

    files = [demo_file(tmp_path / "task0.hdf5")]
    other = tmp_path / "task1.hdf5"  # the same episodes under another instruction
    header = libero_header(
        bddl_file="/x/libero_10/KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl",
        language="turn on the stove and put the moka pot on it",
        problem_name="libero_kitchen_tabletop_manipulation",
        image_size=16,
        views=("agentview", "robot0_eye_in_hand"),
    )
    eps = [
        episode_from_rows(rows, views=("agentview", "robot0_eye_in_hand"))
        for _, rows in load_episodes(files[0])
    ]
    write_libero_hdf5(other, eps, header)
    files.append(other)
    store = tmp_path / "store"
    cmd = [
        sys.executable,
        "-m",
        "flip_rl",
        "annotate",
        "--tracker",
        "opencv",
        "--grid",
        "4",
        "--horizon",
        "4",
    ]
    procs = [
        subprocess.Popen(
            [*cmd, "--hdf5", str(f), "--out", str(store)], env=ENV, stdout=subprocess.PIPE, text=True
        )
        for f in files
    ]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert all("2 episodes added" in o for o in outs)
    s = ClipStore.open(store)
    assert len(s.episode_ids()) == 4 and len(s.tasks) == 2 and s.verify().ok
    assert sorted({Path(e["file"]).name for e in s.episodes}) == ["task0.hdf5", "task1.hdf5"]


@pytest.mark.slow
def test_annotate_no_wait_refuses_with_one_line(tmp_path):
    from annotate_fixture import demo_file

    demos = demo_file(tmp_path / "demo.hdf5")
    path = tmp_path / "store"
    _new_store(path)
    marker, release = tmp_path / "held", tmp_path / "release"
    holder = _start(path, "hold", marker, release)
    try:
        _wait_for(marker.exists, "the holder took the lock")
        cmd = [
            sys.executable,
            "-m",
            "flip_rl",
            "annotate",
            "--tracker",
            "opencv",
            "--grid",
            "2",
            "--horizon",
            "2",
        ]
        proc = subprocess.run(
            [*cmd, "--hdf5", str(demos), "--out", str(path), "--no-wait"],
            env=ENV,
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        release.write_text("go")
        holder.wait(timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"is being written by pid {holder.pid} (test holder)" in lines[0], proc.stderr
    assert ClipStore.open(path).episode_ids() == []


def test_a_full_tmpfs_stops_appends_with_one_error_and_keeps_the_store(tmp_path):
    """A real full disk: a 512 kB tmpfs in a private mount namespace (skipped where it cannot be mounted).
    Disk space for the rows is reserved when the rows files are laid out, so a full disk is an error at
    that moment, not a SIGBUS while writing into a memory map."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1)")
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {tmp_path}"], capture_output=True
    )
    if probe.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    script = (
        f'mount -t tmpfs -o size=512k tmpfs "$1" && exec "{sys.executable}" "{WORKER}" "$1/store" diskfull'
    )
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    proc = subprocess.run(
        ["unshare", "-m", "sh", "-c", script, "sh", str(mnt)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["appended"] > 3 and "no space left on the device" in result["error"]
    assert f"the store is unchanged ({result['appended']} episodes)" in result["error"]
    assert result["verify_ok"] and result["same"] and result["sources_ok"]
