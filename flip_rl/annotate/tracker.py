"""``make_tracker``: the tracker a config names; episode frames (+ optional simulator states) in, tracks out.

tracker = make_tracker(cfg, renderer=...)   # SimTracker | OpenCVTracker | CoTrackerAdapter
tracks = tracker.track(frames, grid=8, horizon=8, states=states)
tracks[FLOW_POINTS]   # T×V×L×K×2 float32, tracks of frame t's grid over frames t..t+L-1 (pixels, u right,
                      #   v down); [:, :, 0] is the grid; past the last frame a track holds still
tracks[FLOW_VISIBLE]  # T×V×L×K bool

The interface they share (:class:`~flip_rl.annotate.tracks.Tracker`) and its input checks live in tracks.py.
"""

from __future__ import annotations

from typing import Any

from flip_rl.annotate.cotracker import CoTrackerAdapter
from flip_rl.annotate.opencv_tracker import OpenCVTracker
from flip_rl.annotate.sim_tracker import SimTracker
from flip_rl.annotate.tracks import Tracker
from flip_rl.errors import InputError

__all__ = ["TRACKERS", "Tracker", "make_tracker"]

TRACKERS = ("sim", "opencv", "cotracker")


def make_tracker(cfg: Any, *, renderer: Any = None) -> Tracker:
    """The tracker ``cfg.tracker`` names (``cfg`` an :class:`~flip_rl.config.AnnotateConfig`).

    ``sim`` needs ``renderer`` (a StateRenderer with depth and segmentation, per scene)."""
    if cfg.tracker == "sim":
        if renderer is None:
            raise InputError("the sim tracker needs a StateRenderer of the episode's scene")
        return SimTracker(
            renderer, depth_tolerance=cfg.depth_tolerance, depth_tolerance_rel=cfg.depth_tolerance_rel
        )
    if cfg.tracker == "opencv":
        return OpenCVTracker(
            preset=cfg.opencv_preset,
            finest_scale=cfg.opencv_finest_scale,
            abs_threshold=cfg.fb_abs_threshold,
            rel_threshold=cfg.fb_rel_threshold,
        )
    if cfg.tracker == "cotracker":
        return CoTrackerAdapter(cfg.cotracker_path, model_name=cfg.cotracker_model)
    raise InputError(f"unknown tracker {cfg.tracker!r}; expected one of {TRACKERS}")
