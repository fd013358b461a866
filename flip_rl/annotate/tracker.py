"""The interface all trackers share: an episode's frames (+ optional simulator states) in, per-frame tracks out.

tracker = make_tracker(cfg, renderer=...)   # SimTracker | OpenCVTracker | CoTrackerAdapter
tracks = tracker.track(frames, grid=8, horizon=8, states=states)
tracks[FLOW_POINTS]   # T×V×L×K×2 float32, tracks of frame t's grid over frames t..t+L-1 (pixels, u right,
                      #   v down); [:, :, 0] is the grid; past the last frame a track holds still
tracks[FLOW_VISIBLE]  # T×V×L×K bool
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from tensordict import TensorDict

from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE
from flip_rl.errors import InputError


class Tracker(Protocol):
    """Tracks a grid of query points from every frame of an episode over the next ``horizon`` frames."""

    name: str
    needs_states: bool

    def track(
        self,
        frames: torch.Tensor | np.ndarray,
        *,
        grid: int,
        horizon: int,
        states: np.ndarray | None = None,
    ) -> TensorDict:
        """``frames`` T×V×3×H×W uint8 (upright) [, ``states`` T×S] → TensorDict[T] of FLOW_POINTS, FLOW_VISIBLE."""
        ...


def check_frames(frames: Any) -> torch.Tensor:
    """Validate an episode's frames: T×V×3×H×W uint8 → torch tensor (no copy where possible)."""
    t = torch.as_tensor(np.asarray(frames)) if not isinstance(frames, torch.Tensor) else frames
    if t.ndim != 5 or t.shape[2] != 3 or t.dtype != torch.uint8:
        raise InputError(f"frames must be T×V×3×H×W uint8, got shape {tuple(t.shape)} dtype {t.dtype}")
    if t.shape[0] < 1:
        raise InputError("frames: an episode needs at least one frame")
    return t


def check_horizon(horizon: int, grid: int) -> None:
    if int(horizon) < 1:
        raise InputError(f"horizon must be >= 1 (frames per track, the first is the grid), got {horizon}")
    if int(grid) < 1:
        raise InputError(f"grid must be >= 1, got {grid}")


def future_index(num_frames: int, horizon: int) -> np.ndarray:
    """T×L frame index of step i of the track started at t: ``min(t + i, T - 1)`` (tracks hold still at the end)."""
    t = np.arange(num_frames)[:, None]
    return np.minimum(t + np.arange(horizon)[None, :], num_frames - 1)


def tracks_td(points: np.ndarray | torch.Tensor, visible: np.ndarray | torch.Tensor) -> TensorDict:
    """Pack T×V×L×K×2 points and T×V×L×K visibility into a TensorDict[T]."""
    points = torch.as_tensor(np.asarray(points, dtype=np.float32))
    visible = torch.as_tensor(np.asarray(visible, dtype=bool))
    return TensorDict({FLOW_POINTS: points, FLOW_VISIBLE: visible}, batch_size=[points.shape[0]])


TRACKERS = ("sim", "opencv", "cotracker")


def make_tracker(cfg: Any, *, renderer: Any = None) -> Tracker:
    """The tracker ``cfg.tracker`` names (``cfg`` an :class:`~flip_rl.config.AnnotateConfig`).

    ``sim`` needs ``renderer`` (a StateRenderer with depth and segmentation, per scene)."""
    if cfg.tracker == "sim":
        from flip_rl.annotate.sim_tracker import SimTracker

        if renderer is None:
            raise InputError("the sim tracker needs a StateRenderer of the episode's scene")
        return SimTracker(
            renderer, depth_tolerance=cfg.depth_tolerance, depth_tolerance_rel=cfg.depth_tolerance_rel
        )
    if cfg.tracker == "opencv":
        from flip_rl.annotate.opencv_tracker import OpenCVTracker

        return OpenCVTracker(
            preset=cfg.opencv_preset,
            finest_scale=cfg.opencv_finest_scale,
            abs_threshold=cfg.fb_abs_threshold,
            rel_threshold=cfg.fb_rel_threshold,
        )
    if cfg.tracker == "cotracker":
        from flip_rl.annotate.cotracker import CoTrackerAdapter

        return CoTrackerAdapter(cfg.cotracker_path, model_name=cfg.cotracker_model)
    raise InputError(f"unknown tracker {cfg.tracker!r}; expected one of {TRACKERS}")
