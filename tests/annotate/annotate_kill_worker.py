"""Annotates LIBERO HDF5 files into a clip store and stops (until killed) just before a commit; used by
test_pipeline_faults.py.

    python annotate_kill_worker.py STORE MARKER MOMENT INPUT_DIR

MOMENT: ``grow_commit`` (the store has copied its rows into a bigger directory and is about to rewrite
store.json to name it) or ``episode_commit`` (the third episode's rows, states, language row and storage
metadata are written, store.json is not).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from flip_rl.config import AnnotateConfig, DataConfig
from flip_rl.data import schema as S
from flip_rl.data.hdf5 import episode_from_rows, libero_header, write_libero_hdf5

VIEWS = ("agentview", "robot0_eye_in_hand")
CFG = AnnotateConfig(grid=4, horizon=4, tracker="opencv")
DATA = DataConfig(language_encoder="hash:16", val_episodes_per_task=1)
TASKS = {  # file stem → instruction (LIBERO-10 names, so the files look like collected demos)
    "a_demo": "put both the alphabet soup and the tomato sauce in the basket",
    "b_demo": "put the black bowl in the bottom drawer of the cabinet and close it",
}


def write_demo_file(path: Path, language: str, n: int = 2, size: int = 32, seed: int = 0) -> None:
    """A LIBERO-layout file of ``n`` short episodes of a moving texture (both views the same)."""
    rng = np.random.default_rng(seed)
    big = (rng.random((96, 96, 3)) * 255).astype(np.uint8)
    episodes = []
    for i in range(n):
        t = 8 + i
        video = np.stack([big[10 + 2 * k : 10 + 2 * k + size, 20 : 20 + size] for k in range(t)])
        pixels = torch.from_numpy(np.ascontiguousarray(video.transpose(0, 3, 1, 2)))[:, None].repeat(
            1, 2, 1, 1, 1
        )
        rows = TensorDict(
            {
                S.PIXELS: pixels,
                S.PROPRIO: torch.rand(t, 15) * 0.1,
                S.SIM_STATE: torch.rand(t, 12, dtype=torch.float64),
                S.ACTION: torch.rand(t, 7),
                S.SUCCESS: torch.arange(t) == t - 1,
            },
            batch_size=[t],
        )
        episodes.append(episode_from_rows(rows, views=VIEWS))
    header = libero_header(
        bddl_file=f"/elsewhere/{path.stem}.bddl",
        language=language,
        problem_name="libero_tabletop_manipulation",
        image_size=size,
        views=VIEWS,
    )
    write_libero_hdf5(path, episodes, header)


def write_inputs(folder: Path) -> list[Path]:
    """Two files (two tasks, two episodes each) in ``folder``."""
    files = []
    for k, (stem, language) in enumerate(TASKS.items()):
        files.append(folder / f"{stem}.hdf5")
        write_demo_file(files[-1], language, seed=k)
    return files


def main(store: str, marker: str, moment: str, inputs: str) -> None:
    from flip_rl.annotate.pipeline import annotate_hdf5
    from flip_rl.data import store as store_mod

    write_text_atomic = store_mod.write_text_atomic
    meta_file = Path(store) / store_mod.META_FILE
    named = {"rows_dir": json.loads(meta_file.read_text()).get("rows_dir", store_mod.ROWS_DIR)}

    def stop_before_commit(path, text):
        if Path(path).name == store_mod.META_FILE:
            doc = json.loads(text)
            grows = doc.get("rows_dir", store_mod.ROWS_DIR) != named["rows_dir"]
            if (moment == "grow_commit" and grows) or (
                moment == "episode_commit" and len(doc["episodes"]) == 3
            ):
                Path(marker).write_text("stopped")
                time.sleep(600)  # until the test kills this process
            named["rows_dir"] = doc.get("rows_dir", store_mod.ROWS_DIR)
        write_text_atomic(path, text)

    store_mod.write_text_atomic = stop_before_commit
    annotate_hdf5([inputs], store, CFG, DATA, progress=False)


if __name__ == "__main__":
    main(*sys.argv[1:5])
