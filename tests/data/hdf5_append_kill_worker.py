"""Appends episodes to a LIBERO HDF5 file, stopping (until killed) inside the third append, after its datasets
were written into the temporary copy and before the rename; used by test_hdf5_faults.py.

    python hdf5_append_kill_worker.py FILE MARKER
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from flip_rl.data import hdf5
from flip_rl.data import schema as S

VIEWS = ("agentview", "robot0_eye_in_hand")
SIZE = 16


def episode(t: int, seed: int) -> dict:
    """One LIBERO demo dict of ``t`` random steps."""
    g = torch.Generator().manual_seed(seed)
    rows = TensorDict(
        {
            S.PIXELS: torch.randint(0, 255, (t, 2, 3, SIZE, SIZE), generator=g, dtype=torch.uint8),
            S.PROPRIO: torch.rand(t, 15, generator=g),
            S.SIM_STATE: torch.rand(t, 12, generator=g, dtype=torch.float64),
            S.ACTION: torch.rand(t, 7, generator=g),
            S.SUCCESS: torch.arange(t) == t - 1,
        },
        batch_size=[t],
    )
    return hdf5.episode_from_rows(rows, views=VIEWS, attrs={"seed": seed})


def header() -> dict:
    return hdf5.libero_header(
        bddl_file="/elsewhere/task.bddl",
        language="put the bowl on the plate",
        problem_name="libero_tabletop_manipulation",
        image_size=SIZE,
        views=VIEWS,
    )


def main(file: str, marker: str) -> None:
    path = Path(file)
    write_demo = hdf5._write_demo

    def stop_in_third_append(data, name, ep):
        n = write_demo(data, name, ep)
        if name == "demo_2":
            data.file.flush()
            Path(marker).write_text("stopped")
            time.sleep(600)  # until the test kills this process
        return n

    hdf5._write_demo = stop_in_third_append
    for i in range(10):
        hdf5.append_libero_hdf5(path, [episode(5 + i, i)], header())


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
