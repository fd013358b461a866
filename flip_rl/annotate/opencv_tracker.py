"""A video tracker for data without simulator state: OpenCV DIS dense optical flow, chained over L steps.

Forward and backward DIS flows are computed once per pair of consecutive frames and reused by every track
passing through that pair. A track moves by the forward flow sampled (bilinearly) at its current position;
it is marked invisible from the first step whose forward-backward check fails
(``|f(p) + b(p + f(p))| > abs_threshold + rel_threshold · (|f| + |b|)``, pixels) or that leaves the image,
and stays invisible after that (its later positions keep following the flow but are not trusted).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from tensordict import TensorDict

from flip_rl.annotate.grid import query_grid
from flip_rl.annotate.tracks import check_frames, check_horizon, tracks_td
from flip_rl.errors import InputError

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def sample_field(field: np.ndarray, frame: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of per-pixel vectors ``field`` (N×H×W×2) of frame ``frame[j]`` at ``points[j]`` (M×2,
    pixel units with centres at +0.5) → M×2. Points outside are clamped to the border."""
    _, h, w, _ = field.shape
    x = np.clip(points[:, 0] - 0.5, 0, w - 1)
    y = np.clip(points[:, 1] - 0.5, 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    f = field
    top = f[frame, y0, x0] * (1 - ax) + f[frame, y0, x1] * ax
    bot = f[frame, y1, x0] * (1 - ax) + f[frame, y1, x1] * ax
    return top * (1 - ay) + bot * ay


class OpenCVTracker:
    """Chained DIS optical flow with a forward-backward visibility check (module docstring)."""

    name = "opencv"
    needs_states = False

    def __init__(
        self,
        *,
        preset: str = "medium",
        finest_scale: int | None = 0,
        abs_threshold: float = 1.0,
        rel_threshold: float = 0.1,
    ) -> None:
        if preset not in _PRESETS:
            raise InputError(f"OpenCV DIS preset {preset!r}: expected one of {sorted(_PRESETS)}")
        self.preset, self.finest_scale = preset, finest_scale
        self.abs_threshold, self.rel_threshold = float(abs_threshold), float(rel_threshold)

    def _dis(self) -> cv2.DISOpticalFlow:
        dis = cv2.DISOpticalFlow_create(_PRESETS[self.preset])
        if self.finest_scale is not None:
            dis.setFinestScale(int(self.finest_scale))
        return dis

    def flows(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward (t→t+1) and backward (t+1→t) flows of T grey frames → two (T-1)×H×W×2 float32 arrays."""
        dis = self._dis()
        t_len, h, w = gray.shape
        fwd = np.zeros((max(t_len - 1, 1), h, w, 2), np.float32)
        bwd = np.zeros_like(fwd)
        for t in range(t_len - 1):
            fwd[t] = dis.calc(gray[t], gray[t + 1], None)
            bwd[t] = dis.calc(gray[t + 1], gray[t], None)
        return fwd, bwd

    def track_view(
        self, gray: np.ndarray, grid_uv: np.ndarray, horizon: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tracks of one view's T grey frames → points T×L×K×2, visible T×L×K."""
        t_len, h, w = gray.shape
        k = grid_uv.shape[0]
        fwd, bwd = self.flows(gray)
        points = np.empty((t_len, horizon, k, 2), np.float32)
        visible = np.empty((t_len, horizon, k), bool)
        p = np.broadcast_to(grid_uv[None], (t_len, k, 2)).astype(np.float64).copy()
        vis = np.ones((t_len, k), bool)
        points[:, 0], visible[:, 0] = p, vis
        starts = np.arange(t_len)
        for i in range(1, horizon):
            src = starts + i - 1  # frame the track is on before this step
            live = src < t_len - 1  # tracks past the last frame hold still
            if live.any():
                ts = np.flatnonzero(live)
                frame = np.repeat(src[ts], k)
                cur = p[ts].reshape(-1, 2)
                f = sample_field(fwd, frame, cur)
                nxt = cur + f
                b = sample_field(bwd, frame, nxt)
                err = np.linalg.norm(f + b, axis=-1)
                ok = err <= self.abs_threshold + self.rel_threshold * (
                    np.linalg.norm(f, axis=-1) + np.linalg.norm(b, axis=-1)
                )
                inside = (nxt[:, 0] >= 0) & (nxt[:, 0] < w) & (nxt[:, 1] >= 0) & (nxt[:, 1] < h)
                p[ts] = nxt.reshape(-1, k, 2)
                vis[ts] &= (ok & inside).reshape(-1, k)
            points[:, i], visible[:, i] = p, vis
        return points, visible

    def track(
        self,
        frames: torch.Tensor | np.ndarray,
        *,
        grid: int,
        horizon: int,
        states: np.ndarray | None = None,
    ) -> TensorDict:
        """``frames`` T×V×3×H×W uint8 → TensorDict[T] of FLOW_POINTS / FLOW_VISIBLE (``states`` ignored)."""
        check_horizon(horizon, grid)
        f = check_frames(frames).numpy()
        t_len, v_len, _, h, w = f.shape
        grid_uv = query_grid(grid, h, w).numpy().astype(np.float64)
        points = np.empty((t_len, v_len, horizon, grid * grid, 2), np.float32)
        visible = np.empty((t_len, v_len, horizon, grid * grid), bool)
        for v in range(v_len):
            rgb = np.ascontiguousarray(f[:, v].transpose(0, 2, 3, 1))
            gray = np.stack([cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in rgb])
            points[:, v], visible[:, v] = self.track_view(gray, grid_uv, horizon)
        return tracks_td(points, visible)
