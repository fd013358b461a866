"""What checking the clip store's checksums costs: ``sample(verify=True)`` against plain sampling, ``episode``
with and without ``verify``, and a whole ``verify()`` pass.

    python benchmarks/store_verify.py                      # a synthetic store of the tiny preset's shape
    python benchmarks/store_verify.py --store RUN --batches 300    # RUN/store of a recipe run, or a store

``--store`` is a clip store or a recipe run directory (its ``store/``: ``python recipes/flip_libero.py
run_dir=RUN stages=[collect,annotate]``); without it a synthetic store is written to a temporary folder.

A verifying store checks each episode the first time a batch reads it (crc32 of its rows), then remembers it:
the cost is one pass over the store per store object, spread over the first batches. Prints wall and CPU
seconds; on a shared machine the CPU figures are the steadier ones.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from flip_rl.data.store import ClipStore
from flip_rl.testing.stores import write_synthetic_store


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(wall s, CPU s) of ``repeats`` calls of ``fn``."""
    w, c = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        fn()
    return time.perf_counter() - w, time.process_time() - c


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--store", default=None, help="a clip store or a recipe run directory (default: a synthetic store)"
    )
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--episodes", type=int, default=12, help="synthetic store: episodes (of ~150 frames)")
    args = p.parse_args()
    if args.store is not None:
        found = [c for c in (Path(args.store), Path(args.store) / "store") if (c / "store.json").exists()]
        if not found:
            p.error(
                f"--store {args.store}: neither a clip store (no store.json) nor a recipe run directory with store/"
            )
        args.store = str(found[0])
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        if args.store is None:
            path = Path(tmp) / "store"
            write_synthetic_store(
                path,
                tasks=2,
                episodes_per_task=max(args.episodes // 2, 1),
                length=150,
                image_size=64,
                views=2,
                grid=8,
                horizon=8,
                history=2,
            )
        else:
            path = Path(args.store)
        probe = ClipStore.open(path, history=2)
        mb = sum(f.stat().st_size for f in probe.rows_dir.rglob("*.memmap")) / 1e6
        print(
            f"store {path}: {len(probe.episode_ids())} episodes, {len(probe)} frames, rows files {mb:.1f} MB"
        )
        split = None
        g = torch.Generator().manual_seed(0)

        def run(verify: bool) -> tuple[float, float, float, float]:
            store = ClipStore.open(path, history=2)
            store.sample(args.batch_size, split=split, generator=g)  # maps the rows, warms the page cache
            first = _timed(lambda: store.sample(args.batch_size, split=split, generator=g, verify=verify), 1)
            rest = _timed(
                lambda: store.sample(args.batch_size, split=split, generator=g, verify=verify),
                args.batches - 1,
            )
            return first[0], first[1], first[0] + rest[0], first[1] + rest[1]

        for _ in range(2):  # page cache
            run(False)
        plain = run(False)
        checked = run(True)
        plain2 = run(False)
        base_wall, base_cpu = (plain[2] + plain2[2]) / 2, (plain[3] + plain2[3]) / 2
        print(
            f"sample({args.batch_size}) x {args.batches}: plain {base_wall:.3f} s wall / {base_cpu:.3f} s CPU; "
            f"verify=True {checked[2]:.3f} s / {checked[3]:.3f} s "
            f"(overhead {100 * (checked[3] / base_cpu - 1):+.1f} % CPU, {100 * (checked[2] / base_wall - 1):+.1f} % wall)"
        )
        print(
            f"  first batch: plain {plain[0] * 1e3:.1f} ms, verify=True {checked[0] * 1e3:.1f} ms wall "
            "(it checks every episode the batch reads)"
        )
        print(
            f"  steady state (all episodes checked): per batch plain {base_cpu / args.batches * 1e3:.2f} ms CPU, "
            f"verify=True {(checked[3] - checked[1]) / (args.batches - 1) * 1e3:.2f} ms CPU"
        )
        store = ClipStore.open(path, history=2)
        eids = store.episode_ids()
        _timed(lambda: [store.episode(e) for e in eids], 1)
        e_plain = _timed(lambda: [store.episode(e) for e in eids], 3)
        e_check = _timed(lambda: [store.episode(e, verify=True) for e in eids], 3)
        e_plain2 = _timed(lambda: [store.episode(e) for e in eids], 3)
        e_plain = ((e_plain[0] + e_plain2[0]) / 2, (e_plain[1] + e_plain2[1]) / 2)
        print(
            f"episode() over all episodes x 3: plain {e_plain[1]:.3f} s CPU, verify=True {e_check[1]:.3f} s CPU "
            f"(overhead {100 * (e_check[1] / e_plain[1] - 1):+.1f} %)"
        )
        wall, cpu = _timed(lambda: store.verify(), 1)
        print(f"verify(): {wall:.3f} s wall / {cpu:.3f} s CPU, {mb / max(wall, 1e-9):.0f} MB/s")


if __name__ == "__main__":
    main()
