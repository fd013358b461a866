"""The value module's ROC-AUC on closed-loop rollouts: episode logs and videos as the closed loop writes
them, read back, cut to the value's view, scored; ``flip-rl eval value --rollouts`` prints the targets line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flip_rl import cli
from flip_rl.config import load_config
from flip_rl.data.store import ClipStore
from flip_rl.data.value_samples import view_pixels
from flip_rl.errors import InputError
from flip_rl.evaluation import value_rollouts
from flip_rl.evaluation.closed_loop import EPISODES_FILE, append_line, open_episode_log
from flip_rl.evaluation.value_rollouts import (
    language_embeddings,
    read_rollouts,
    rollout_frames,
    rollout_scorer,
    score_rollouts,
)
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers import value as value_trainer
from flip_rl.viz.media import frame_to_hwc, write_mp4

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = [
    "value.conv_channels=[8,16,16]",
    "value.frame_dim=32",
    "value.embed_dim=16",
    "value.language_hidden=32",
    "value.train.logger=''",
    "value.val_batches=1",
    "value.clip_length=1",
    "value.train.steps=2",
    "value.train.batch_size=4",
]
SIZE = 32


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("value_rollouts")
    store = write_synthetic_store(
        root / "store", tasks=2, episodes_per_task=2, length=8, image_size=SIZE, views=2
    )
    cfg = load_config("tiny", SMALL)
    value_trainer.train(cfg, store, root / "run")
    return cfg, root / "store", root / "run" / "ckpt"


def _instruction(task: str) -> str:
    return {"toy/0": "synthetic task 0", "toy/1": "synthetic task 1"}.get(
        task, "an instruction not in the store"
    )


def _video_frame(frames: torch.Tensor, t: int) -> np.ndarray:
    """episode_frames' layout: both camera views at 2× the image size, then one plan column."""
    cols = [frame_to_hwc(frames[t, v], 2) for v in range(frames.shape[1])]
    return np.concatenate([*cols, np.zeros_like(cols[0])], axis=1)


def _write_rollouts(out: Path, store: ClipStore, outcomes: list[bool], video_every: int = 1) -> None:
    """A closed-loop output folder: the episode log (header with views and image size) and one video per
    ``video_every``-th episode, each showing a store episode (successful rollouts: task 0's)."""
    log = out / EPISODES_FILE
    open_episode_log(log, {"suite": "toy", "views": ["view0", "view1"], "image_size": SIZE})
    eids = list(store.episode_ids())
    for i, success in enumerate(outcomes):
        task = 0 if success else 1
        record = {"init_state": i, "success": success, "length": 8, "task": f"toy/{task}"}
        if i % video_every == 0:
            pixels = store.episode(eids[i % len(eids)]).get(("obs", "pixels"))
            path = out / "videos" / f"task{task}_init{i}_{'ok' if success else 'fail'}.mp4"
            write_mp4(path, [_video_frame(pixels, t) for t in range(pixels.shape[0])], fps=4)
            record["video"] = str(path)
        append_line(log, record)


def test_frames_come_back_from_the_video_at_the_value_view(tmp_path):
    store = write_synthetic_store(
        tmp_path / "store", tasks=1, episodes_per_task=1, length=8, image_size=SIZE, views=2
    )
    _write_rollouts(tmp_path / "eval", store, [True])
    (rollout,) = read_rollouts(tmp_path / "eval")
    assert rollout.views == ("view0", "view1") and rollout.image_size == SIZE and rollout.success
    truth = view_pixels(store.episode(next(iter(store.episode_ids()))), 1)
    frames = rollout_frames(rollout, 1, SIZE)
    assert frames.shape == truth.shape and frames.dtype == torch.uint8
    assert (frames.float() - truth.float()).abs().mean() < 8  # mp4 compression only
    with pytest.raises(InputError, match="value view 2, but the video has 2 camera view"):
        rollout_frames(rollout, 2, SIZE)


def test_a_moved_run_finds_its_videos_beside_the_log(tmp_path):
    store = write_synthetic_store(tmp_path / "store", tasks=1, episodes_per_task=1, length=8, image_size=SIZE)
    _write_rollouts(tmp_path / "eval", store, [True, False], video_every=2)
    (tmp_path / "eval").rename(tmp_path / "moved")
    with_video, without = read_rollouts(tmp_path / "moved")
    assert with_video.video is not None and with_video.video.parent == tmp_path / "moved" / "videos"
    assert without.video is None
    with pytest.raises(InputError, match="no episodes.jsonl below it"):
        read_rollouts(tmp_path / "store")


def test_scores_and_the_refusal_name_the_counts(trained, tmp_path, monkeypatch):
    cfg, store_path, ckpt = trained
    monkeypatch.setattr(value_rollouts, "task_instruction", _instruction)
    store = ClipStore.open(store_path)
    module = value_trainer.load_value_module(ckpt)
    _write_rollouts(tmp_path / "ladder" / "flip_f", store, [True] * 10 + [False] * 11, video_every=1)
    _write_rollouts(tmp_path / "ladder" / "expert", store, [True] * 3, video_every=99)  # only one video
    scores = score_rollouts(module, store, read_rollouts(tmp_path / "ladder"), last_k=2)
    assert (scores["n_success"], scores["n_failure"], scores["skipped_without_video"]) == (11, 11, 2)
    assert all(np.isfinite(scores["success_scores"] + scores["failure_scores"]))
    few = read_rollouts(tmp_path / "ladder" / "flip_f")[:15]
    with pytest.raises(
        InputError, match=r"with videos, got 10 successful and 5 failed \(0 more without a video\)"
    ):
        score_rollouts(module, store, few)
    embedded = language_embeddings(store, ["toy/1", "toy/9"])  # toy/9: encoded with the store's encoder
    assert torch.equal(embedded["toy/1"], torch.as_tensor(store.language_table[1]).float())
    assert embedded["toy/9"].shape == (16,)


def test_cli_eval_value_with_rollouts_prints_the_targets_line(trained, tmp_path, monkeypatch, capsys):
    cfg, store_path, ckpt = trained
    monkeypatch.setattr(value_rollouts, "task_instruction", _instruction)
    _write_rollouts(tmp_path / "ladder" / "flip_f", ClipStore.open(store_path), [True] * 10 + [False] * 10)
    argv = ["eval", "value", "--store", str(store_path), "--ckpt", str(ckpt), *SMALL]
    assert cli.main([*argv, "--rollouts", str(tmp_path / "ladder")]) == 0
    lines = capsys.readouterr().out.splitlines()
    line = next(x for x in lines if x.startswith("value: "))
    assert "Spearman with time " in line and "vs time 1.00 (target ≥ 0.8: " in line
    assert " | rollout ROC-AUC " in line and "vs chance 0.50 (target ≥ 0.9: " in line
    assert cli.main(argv) == 0  # without rollouts: the Spearman target alone
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("value: "))
    assert "ROC-AUC" not in line
    assert cli.main(["eval", "action", "--ckpt", str(ckpt), "--rollouts", str(tmp_path)]) == 2
    assert "--rollouts scores closed-loop episodes with the value module" in capsys.readouterr().err
    assert (
        value_trainer.evaluate(
            cfg, str(store_path), ckpt, rollout_scores=rollout_scorer(tmp_path / "ladder")
        )["rollouts"]["n_success"]
        == 10
    )
