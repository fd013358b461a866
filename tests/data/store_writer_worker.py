"""A writer of a clip store, for tests/data/test_store_faults.py.

    python store_writer_worker.py STORE append NAME COUNT [MARKER KILL_AT]   # COUNT episodes, sources NAME/i
    python store_writer_worker.py STORE hold MARKER RELEASE                  # hold the lock until RELEASE exists
    python store_writer_worker.py STORE fsize LIMIT NAME LENGTH              # one append under ulimit -f LIMIT
    python store_writer_worker.py STORE diskfull                             # append until the disk is full

``append`` with MARKER stops (until killed) holding the lock inside the append of episode KILL_AT, after its
rows and states are written and before store.json commits it.
"""

from __future__ import annotations

import json
import resource
import signal
import sys
import time
import zlib
from pathlib import Path

import torch

from flip_rl.data import schema as S
from flip_rl.data import store as store_mod
from flip_rl.data.store import ClipStore
from flip_rl.testing.stores import synthetic_episode


def episode(name: str, i: int, length: int | None = None):
    """The rows writer ``name`` appends as its episode ``i`` (deterministic), with simulator states."""
    g = torch.Generator().manual_seed(zlib.crc32(f"{name}/{i}".encode()))
    t = length or 5 + int(torch.randint(6, (1,), generator=g))
    rows = synthetic_episode(t, image_size=16, grid=2, horizon=2, generator=g)
    rows.set(S.SIM_STATE, torch.rand(t, 6, generator=g, dtype=torch.float64))
    return rows


def main(store: str, mode: str, *args: str) -> None:
    if mode == "append":
        name, count = args[0], int(args[1])
        marker, kill_at = (Path(args[2]), int(args[3])) if len(args) > 2 else (None, -1)
        if marker is not None:
            commit = ClipStore._commit

            def stop_before_commit(self, doc):
                if any(e.get("source") == f"{name}/{kill_at}" for e in doc["episodes"]):
                    marker.write_text("stopped")
                    time.sleep(600)  # holding the writer lock, until the test kills this process
                commit(self, doc)

            ClipStore._commit = stop_before_commit
        s = ClipStore.open(store)
        for i in range(count):
            s.add_episode(episode(name, i), language=f"task of {name}", source=f"{name}/{i}")
    elif mode == "hold":
        marker, release = Path(args[0]), Path(args[1])
        with ClipStore.writer(store, what="test holder"):
            marker.write_text("held")
            while not release.exists():
                time.sleep(0.02)
    elif mode == "fsize":
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        limit, name, length = int(args[0]), args[1], int(args[2])
        s = ClipStore.open(store)
        rows = episode(name, 0, length)
        rows.set(S.SIM_STATE, torch.rand(length, 4000, dtype=torch.float64))  # a large states file
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        try:
            s.add_episode(rows, language="task under a file-size limit", source=f"{name}/0")
        except store_mod.StoreError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(3)
    elif mode == "diskfull":  # prints what it appended, the error, and what a reopened store holds
        s = ClipStore.create(
            store, image_size=16, views=["view0"], grid=2, horizon=2, language_encoder="hash:16", capacity=16
        )
        n, error = 0, None
        while n < 100_000:
            try:
                s.add_episode(episode("d", n), language="task d", source=f"d/{n}")
            except store_mod.StoreError as e:
                error = str(e)
                break
            n += 1
        again = ClipStore.open(store)
        same = all(
            torch.equal(again.episode(i, verify=True)[S.PIXELS], episode("d", i)[S.PIXELS]) for i in range(n)
        )
        sources = [e["source"] for e in again.episodes]
        print(
            json.dumps(
                {
                    "appended": n,
                    "error": error,
                    "verify_ok": again.verify().ok,
                    "same": same,
                    "sources_ok": sources == [f"d/{i}" for i in range(n)],
                }
            )
        )
    else:
        raise SystemExit(f"unknown mode {mode}")


if __name__ == "__main__":
    main(*sys.argv[1:])
