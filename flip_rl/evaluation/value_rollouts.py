"""The value module's scores of closed-loop rollouts: does it tell successful episodes from failed ones?

    scorer = rollout_scorer("runs/tiny/ladder")                  # every episodes.jsonl below, with videos
    metrics = value_trainer.evaluate(cfg, store, ckpt, rollout_scores=scorer)   # + rollout_auc, its target
    flip-rl eval value --store STORE --ckpt CKPT --rollouts RUN/ladder

The rollouts are the episode logs that :func:`~flip_rl.evaluation.closed_loop.evaluate_closed_loop` writes
(``episodes.jsonl``: the setting's header, then one record per episode with ``task`` ``"suite/id"``,
``success`` and, with ``eval.video`` on, ``video``) and their mp4s (``videos/``). A video frame is
:func:`~flip_rl.evaluation.closed_loop.episode_frames`' layout: the camera views side by side at
:data:`VIDEO_SCALE` × the policy's image size, then the plan's columns. The value module's view is cut out
of each frame and resized to its image size; an episode's score is the mean value of its last ``last_k``
states (the clip of ``clip_length`` video frames ending at each) under its task's instruction.

What the videos do not hold: under ``eval.render=agent`` (the default) a video holds the planning steps'
frames only (one per ``n_action_steps`` env steps), so the last frame can be up to ``n_action_steps - 1``
steps before the episode's end, and a clip of c > 1 frames spans c planning steps, not c env steps. The
frames went through mp4 compression and a 2× nearest upscale. Episodes without a video (``eval.video``
off, the scripted expert's rows) are skipped and counted (``skipped_without_video``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from flip_rl.annotate.pipeline import read_video
from flip_rl.data.language import make_language_encoder
from flip_rl.envs import libero_tasks
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import EPISODES_FILE, read_episode_log
from flip_rl.metrics.value import MIN_ROLLOUTS_PER_CLASS
from flip_rl.modules.value import LIVValue

VIDEO_SCALE = 2  # episode_frames' upscale of the camera views in an episode video


@dataclass(frozen=True)
class Rollout:
    """One closed-loop episode: its task (``"suite/id"``), outcome, video (None: not written), the log it
    is in, and its frames' layout (camera view names, the policy's image size in px)."""

    task: str
    success: bool
    video: Path | None
    log: Path
    views: tuple[str, ...]
    image_size: int


def _video_path(record: dict[str, Any], log: Path) -> Path | None:
    """The record's video where it was written, else the same name in ``videos/`` beside the log."""
    if not record.get("video"):
        return None
    path = Path(record["video"])
    if path.exists():
        return path
    moved = log.parent / "videos" / path.name
    return moved if moved.exists() else None


def read_rollouts(path: str | Path) -> list[Rollout]:
    """Every episode of the episode log ``path`` or of every ``episodes.jsonl`` below the folder ``path``
    (a run's ``ladder/``, one row's folder, an ``eval/`` folder)."""
    path = Path(path)
    if path.is_file():
        logs = [path]
    elif path.is_dir():
        logs = sorted(path.rglob(EPISODES_FILE))
    else:
        raise InputError(f"--rollouts {path}: no such file or folder (expected a closed-loop output folder)")
    if not logs:
        raise InputError(f"--rollouts {path}: no {EPISODES_FILE} below it (closed-loop or ladder output)")
    out = []
    for log in logs:
        header, records = read_episode_log(log)
        setting = (header or {}).get("setting", {})
        views = tuple(setting.get("views") or ())
        image_size = int(setting.get("image_size") or 0)
        for r in records:
            out.append(
                Rollout(str(r["task"]), bool(r["success"]), _video_path(r, log), log, views, image_size)
            )
    return out


def rollout_frames(rollout: Rollout, view: int, image_size: int) -> torch.Tensor:
    """Frames ``T×3×H×W`` uint8 of camera ``view`` of a rollout's video, resized to ``image_size`` px."""
    if rollout.video is None:
        raise InputError(f"{rollout.log}: an episode of {rollout.task} has no video")
    video = read_video(rollout.video)  # T×H'×W'×3 RGB
    side = video.shape[1]  # a view's column is as wide as the frame is high
    n_views = len(rollout.views) or video.shape[2] // side
    if not 0 <= view < n_views or video.shape[2] < (view + 1) * side:
        raise InputError(
            f"{rollout.video}: value view {view}, but the video has {n_views} camera view(s) of {side} px"
        )
    if rollout.image_size and side != VIDEO_SCALE * rollout.image_size:
        raise InputError(
            f"{rollout.video}: frames {side} px high, expected {VIDEO_SCALE} × the policy's {rollout.image_size} px"
        )
    crops = video[:, :, view * side : (view + 1) * side]
    frames = np.stack([cv2.resize(f, (image_size, image_size), interpolation=cv2.INTER_AREA) for f in crops])
    return torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()


def task_instruction(task: str) -> str:
    """The language instruction of a LIBERO task key ``"suite/id"``."""
    suite, _, task_id = task.rpartition("/")
    return libero_tasks.get_task(suite, int(task_id)).language


def language_embeddings(store: Any, tasks: list[str]) -> dict[str, torch.Tensor]:
    """Each task key's language embedding ``E``: the store's row of its instruction, else the instruction
    encoded with the store's language encoder."""
    by_text = {t["language_instruction"]: i for i, t in enumerate(store.tasks)}
    table = torch.as_tensor(store.language_table, dtype=torch.float32)
    texts = {task: task_instruction(task) for task in tasks}
    out = {task: table[by_text[text]] for task, text in texts.items() if text in by_text}
    missing = [task for task in tasks if task not in out]
    if missing:
        encoded = make_language_encoder(store.meta["language_encoder"]).encode([texts[t] for t in missing])
        out.update({task: e.float() for task, e in zip(missing, encoded, strict=True)})
    return out


def rollout_counts(rollouts: list[Rollout]) -> tuple[int, int, int]:
    """(successful with a video, failed with a video, without a video)."""
    with_video = [r for r in rollouts if r.video is not None]
    n_pos = sum(r.success for r in with_video)
    return n_pos, len(with_video) - n_pos, len(rollouts) - len(with_video)


def check_rollout_counts(rollouts: list[Rollout]) -> None:
    """InputError, naming the counts, unless at least 10 successful and 10 failed rollouts have a video."""
    n_pos, n_neg, n_without = rollout_counts(rollouts)
    if n_pos < MIN_ROLLOUTS_PER_CLASS or n_neg < MIN_ROLLOUTS_PER_CLASS:
        raise InputError(
            f"rollout ROC-AUC needs at least {MIN_ROLLOUTS_PER_CLASS} successful and {MIN_ROLLOUTS_PER_CLASS} "
            f"failed rollouts with videos, got {n_pos} successful and {n_neg} failed "
            f"({n_without} more without a video)"
        )


@torch.no_grad()
def score_rollouts(module: LIVValue, store: Any, rollouts: list[Rollout], last_k: int = 1) -> dict[str, Any]:
    """The value of each rollout's final state (mean of its last ``last_k`` states' values) under its task's
    instruction; refused before any video is read when fewer than 10 of either outcome have a video.

    Returns ``success_scores`` / ``failure_scores`` (floats), ``n_success`` / ``n_failure`` (scored),
    ``skipped_without_video``, ``last_k`` and ``logs`` (the episode logs read)."""
    check_rollout_counts(rollouts)
    with_video = [r for r in rollouts if r.video is not None]
    module.eval()
    c, view = module.frames_read
    size = module.network.image_size
    language = language_embeddings(store, sorted({r.task for r in with_video}))
    pos, neg = [], []
    for r in with_video:
        curve = module.value_curve(
            rollout_frames(r, view, size), language[r.task], module.network.cfg.eval_batch
        )
        score = float(curve[-max(1, int(last_k)) :].mean())
        (pos if r.success else neg).append(score)
    return {
        "success_scores": pos,
        "failure_scores": neg,
        "n_success": len(pos),
        "n_failure": len(neg),
        "skipped_without_video": len(rollouts) - len(with_video),
        "last_k": int(last_k),
        "clip_frames": int(c),
        "logs": sorted({str(r.log) for r in rollouts}),
    }


def rollout_scorer(path: str | Path, last_k: int = 1) -> Callable[[LIVValue, Any], dict[str, Any]]:
    """The ``rollout_scores`` hook of :func:`flip_rl.trainers.value.evaluate` for the rollouts at ``path``
    (read at once, so a bad path is refused before the module is loaded)."""
    rollouts = read_rollouts(path)

    def scores(module: LIVValue, store: Any) -> dict[str, Any]:
        return score_rollouts(module, store, rollouts, last_k)

    return scores
