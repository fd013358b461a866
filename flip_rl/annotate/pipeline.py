"""Annotation: demos (LIBERO HDF5) or plain videos → tracked query grids → episodes of a clip store.

    flip-rl annotate --hdf5 FILE_OR_DIR --tracker sim --grid 8 --horizon 8 --out STORE [--image-size 64]
    flip-rl annotate --video clip.mp4 --language "open the drawer" --tracker opencv --out STORE

Resumable per episode: an episode already in the store (same source file and demo, or same video path) is
skipped, and each finished episode is committed to the store on its own, so an interrupted run loses at most
the episode in progress. The sim tracker replays the demo's states and renders each frame once; when
``--image-size`` differs from the file's, its renders also become the stored pixels.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from flip_rl.annotate.tracker import make_tracker
from flip_rl.config import AnnotateConfig, DataConfig
from flip_rl.data.hdf5 import HDF5FormatError, load_episodes, read_model_file, validate_libero_hdf5
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE, PIXELS, SIM_STATE
from flip_rl.data.store import ClipStore
from flip_rl.envs.replay import StateRenderer
from flip_rl.errors import InputError

VIDEO_VIEW = "video"
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp")


@dataclass
class AnnotateReport:
    """What a run did: episodes added / skipped, frames annotated, seconds spent, files that failed."""

    added: int = 0
    skipped: int = 0
    frames: int = 0
    seconds: float = 0.0
    failed: list[str] = field(default_factory=list)

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


FAILURES_DIR = "failures"  # where `flip-rl collect` keeps failed expert episodes: not demos


def hdf5_files(paths: Sequence[str | Path]) -> list[Path]:
    """HDF5 files named directly or found (recursively, sorted) in folders, skipping ``failures/`` folders."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.hdf5")) + sorted(p.rglob("*.h5"))
            out.extend(f for f in found if FAILURES_DIR not in f.relative_to(p).parts[:-1])
        elif p.exists():
            out.append(p)
        else:
            raise InputError(
                f"--hdf5 {str(p)!r} does not exist (expected a LIBERO HDF5 file or a folder of them)"
            )
    if not out:
        raise InputError(f"--hdf5 {[str(p) for p in paths]}: no .hdf5/.h5 files found")
    return out


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """T×V×3×H×W uint8 → T×V×3×size×size (area interpolation; frames are square)."""
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    x = frames.permute(0, 1, 3, 4, 2).reshape(-1, frames.shape[-2], frames.shape[-1], 3).numpy()
    out = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in x])
    return torch.from_numpy(out).reshape(*frames.shape[:2], size, size, 3).permute(0, 1, 4, 2, 3).contiguous()


def _source(path: Path, demo: str) -> str:
    return f"{path.resolve()}:{demo}"


def annotate_hdf5(
    paths: Sequence[str | Path],
    store_path: str | Path,
    cfg: AnnotateConfig,
    data: DataConfig | None = None,
    *,
    image_size: int | None = None,
    progress: bool = True,
    wait: bool = True,
) -> AnnotateReport:
    """Annotate every episode of the LIBERO HDF5 files in ``paths`` into the store at ``store_path``, holding
    the store's writer lock throughout (``wait=False``: refuse at once if another process holds it)."""
    with ClipStore.writer(store_path, wait=wait, what=f"annotate {[str(p) for p in paths]}"):
        return _annotate_hdf5(paths, store_path, cfg, data, image_size=image_size, progress=progress)


def _annotate_hdf5(
    paths: Sequence[str | Path],
    store_path: str | Path,
    cfg: AnnotateConfig,
    data: DataConfig | None,
    *,
    image_size: int | None,
    progress: bool,
) -> AnnotateReport:
    data = data or DataConfig()
    report = AnnotateReport()
    files = hdf5_files(paths)
    summaries = []
    for f in files:
        try:
            summaries.append(validate_libero_hdf5(f))
        except HDF5FormatError as e:
            report.failed.append(str(e))
            print(f"flip-rl annotate: skipping {f}: {e}")
    if not summaries:
        raise InputError(f"no valid LIBERO HDF5 file among {[str(f) for f in files]}")
    first = summaries[0]
    size = int(image_size or first.image_size)
    views = list(first.views)
    total = sum(sum(s.num_samples) for s in summaries)
    store = ClipStore.open_or_create(
        store_path,
        image_size=size,
        views=views,
        grid=cfg.grid,
        horizon=cfg.horizon,
        language_encoder=data.language_encoder,
        val_episodes_per_task=data.val_episodes_per_task,
        capacity=max(total, 1),
        tracker=cfg.tracker,
    )
    pending = sum(1 for s in summaries for d in s.demos if not store.has_source(_source(Path(s.path), d)))
    report.skipped = sum(len(s.demos) for s in summaries) - pending
    renderers: dict[Any, Any] = {}
    tracker = None if cfg.tracker == "sim" else make_tracker(cfg)
    bar = tqdm(total=pending, desc=f"annotate ({cfg.tracker})", unit="episode", disable=not progress)
    try:
        for summary in summaries:
            path = Path(summary.path)
            if list(summary.views) != views:
                report.failed.append(f"{path}: views {summary.views} differ from the store's {views}")
                continue
            todo = [d for d in summary.demos if not store.has_source(_source(path, d))]
            if not todo:
                continue
            if cfg.tracker == "sim":
                key = (Path(summary.bddl_file_name).name, size, tuple(views))
                if key not in renderers:
                    renderers[key] = StateRenderer.from_env_args(
                        summary.bddl_file_name,
                        summary.env_args,
                        image_size=size,
                        views=views,
                        depth=True,
                        segmentation=True,
                        antialias=False,
                    )
                tracker = make_tracker(cfg, renderer=renderers[key])
            for meta, rows in load_episodes(path):
                source = _source(path, meta["demo"])
                if store.has_source(source):
                    continue
                store.task_index(meta["language_instruction"])  # embed a new task before timing
                start = time.perf_counter()
                pixels = rows.get(PIXELS)
                states = rows.get(SIM_STATE).numpy() if SIM_STATE in rows.keys(True) else None
                if cfg.tracker == "sim":
                    model_file = read_model_file(path, meta["demo"])
                    if model_file:  # the demo's placement of the jointless bodies (not in its states)
                        renderers[key].set_fixture_poses_from_xml(model_file)
                    tracks = tracker.track(None, grid=cfg.grid, horizon=cfg.horizon, states=states)
                    if pixels.shape[-1] != size:  # use the tracker's own renders at the new size
                        rgb = tracker.last_record.rgb
                        rows.set(PIXELS, torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 1, 4, 2, 3))))
                else:
                    rows.set(PIXELS, resize_frames(pixels, size))
                    tracks = tracker.track(
                        rows.get(PIXELS), grid=cfg.grid, horizon=cfg.horizon, states=states
                    )
                rows.set(FLOW_POINTS, tracks.get(FLOW_POINTS))
                rows.set(FLOW_VISIBLE, tracks.get(FLOW_VISIBLE))
                store.add_episode(
                    rows,
                    language=meta["language_instruction"],
                    success=meta["success"],
                    source=source,
                    file=str(path),
                    demo=meta["demo"],
                    task_name=meta.get("task_name"),
                    suite=meta.get("suite"),
                    task_id=meta.get("task_id"),
                    # the LIBERO init state (or random placement id) the demo started from, where recorded
                    init_state_id=None if meta.get("init_state_id") is None else int(meta["init_state_id"]),
                )
                report.seconds += time.perf_counter() - start
                report.added += 1
                report.frames += int(rows.batch_size[0])
                bar.update(1)
                bar.set_postfix(frames_per_s=f"{report.frames_per_second:.2f}")
    finally:
        bar.close()
        for r in renderers.values():
            r.close()
    return report


def read_video(path: str | Path) -> np.ndarray:
    """An mp4 (or any OpenCV-readable video) or a folder of images (sorted by name) → T×H×W×3 uint8 RGB."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not files:
            raise InputError(f"--video {str(path)!r}: folder has no {_IMAGE_EXT} images")
        frames = [cv2.imread(str(f), cv2.IMREAD_COLOR) for f in files]
        if any(f is None for f in frames):
            raise InputError(f"--video {str(path)!r}: an image could not be read")
    elif path.is_file():
        cap = cv2.VideoCapture(str(path))
        frames = []
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
        cap.release()
        if not frames:
            raise InputError(
                f"--video {str(path)!r}: no frames could be decoded (expected an mp4 or similar)"
            )
    else:
        raise InputError(
            f"--video {str(path)!r} does not exist (expected a video file or a folder of frames)"
        )
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise InputError(f"--video {str(path)!r}: frames of different sizes {sorted(shapes)}")
    return np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in frames])


def square_frames(video: np.ndarray, size: int | None) -> torch.Tensor:
    """T×H×W×3 → centre-cropped square, resized to ``size`` (default: the short side) → T×1×3×S×S uint8."""
    _, h, w, _ = video.shape
    s = min(h, w)
    top, left = (h - s) // 2, (w - s) // 2
    crop = video[:, top : top + s, left : left + s]
    frames = torch.from_numpy(np.ascontiguousarray(crop.transpose(0, 3, 1, 2)))[:, None]
    return resize_frames(frames, int(size or s))


def annotate_video(
    path: str | Path,
    language: str,
    store_path: str | Path,
    cfg: AnnotateConfig,
    data: DataConfig | None = None,
    *,
    image_size: int | None = None,
    wait: bool = True,
) -> AnnotateReport:
    """Track one plain video (no actions, no simulator state) into the store as an action-free episode."""
    with ClipStore.writer(store_path, wait=wait, what=f"annotate {str(path)!r}"):
        return _annotate_video(path, language, store_path, cfg, data, image_size=image_size)


def _annotate_video(
    path: str | Path,
    language: str,
    store_path: str | Path,
    cfg: AnnotateConfig,
    data: DataConfig | None,
    *,
    image_size: int | None,
) -> AnnotateReport:
    if cfg.tracker == "sim":
        raise InputError("--tracker sim needs simulator states; a plain --video needs opencv or cotracker")
    if not language:
        raise InputError('--video needs --language "<the instruction the video shows>"')
    data = data or DataConfig()
    report = AnnotateReport()
    source = str(Path(path).resolve())
    frames = square_frames(read_video(path), image_size)
    store = ClipStore.open_or_create(
        store_path,
        image_size=int(frames.shape[-1]),
        views=[VIDEO_VIEW],
        grid=cfg.grid,
        horizon=cfg.horizon,
        language_encoder=data.language_encoder,
        val_episodes_per_task=data.val_episodes_per_task,
        capacity=max(int(frames.shape[0]), 1),
        tracker=cfg.tracker,
    )
    if store.has_source(source):
        report.skipped = 1
        return report
    start = time.perf_counter()
    tracks = make_tracker(cfg).track(frames, grid=cfg.grid, horizon=cfg.horizon)
    rows = TensorDict(
        {PIXELS: frames, FLOW_POINTS: tracks.get(FLOW_POINTS), FLOW_VISIBLE: tracks.get(FLOW_VISIBLE)},
        batch_size=[frames.shape[0]],
    )
    store.add_episode(rows, language=language, success=True, source=source, file=source, split="train")
    report.seconds = time.perf_counter() - start
    report.added, report.frames = 1, int(frames.shape[0])
    return report


def cli_annotate(args: argparse.Namespace) -> int:
    """``flip-rl annotate``: see the module docstring."""
    cfg = AnnotateConfig(
        grid=args.grid, horizon=args.horizon, tracker=args.tracker, cotracker_path=args.cotracker_path
    )
    wait = not getattr(args, "no_wait", False)
    if args.video:
        report = annotate_video(
            args.video, args.language, args.out, cfg, image_size=args.image_size, wait=wait
        )
    else:
        report = annotate_hdf5([args.hdf5], args.out, cfg, image_size=args.image_size, wait=wait)
    store = ClipStore.open(args.out)
    print(
        f"annotate: {report.added} episodes added ({report.frames} frames, {report.frames_per_second:.2f} "
        f"frames/s), {report.skipped} already there; store {args.out}: {len(store.episodes)} episodes, "
        f"{len(store)} frames, train {len(store.episode_ids('train'))} / val {len(store.episode_ids('val'))}"
    )
    for f in report.failed:
        print(f"annotate: failed: {f}")
    return 1 if report.failed else 0
