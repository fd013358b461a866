"""What every tracker shares: the :class:`Tracker` interface, the checks of its inputs, the packing of its output.

The trackers (sim_tracker.py, opencv_tracker.py, cotracker.py) build on this module; tracker.py picks one of
them by name (``make_tracker``).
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
