"""Plan videos: the planned frames with their flows drawn over, the real video beside, the value curve.

    frames = plan_video_frames(videos, flows, values, real=real, real_values=real_values)
    write_mp4("plan.mp4", frames, fps=8)

``videos`` H×L×V×3×S×S uint8 (H planning steps of L frames), ``flows`` H×V×L×K×2 pixels, ``values`` H.
Each output frame is one planned frame: per view, the plan (tracks of the current step's flow drawn up
to the current frame) above the real frame; at the right, the value of each planned clip (and of the
real video's clips, dashed grey) with the current step marked.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from flip_rl.viz.media import frame_to_hwc

_TRACK_COLOURS = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
]


def draw_tracks(image: np.ndarray, tracks: torch.Tensor, upto: int, scale: int) -> np.ndarray:
    """Draw K tracks (K×L×2 pixels of the unscaled frame) up to step ``upto`` on an RGB image (in place)."""
    pts = np.nan_to_num(tracks[:, : upto + 1].float().cpu().numpy() * scale).clip(-1e4, 1e4)
    pts = np.ascontiguousarray(pts.round().astype(np.int32))
    for k, track in enumerate(pts):
        colour = _TRACK_COLOURS[k % len(_TRACK_COLOURS)]
        if len(track) > 1:
            cv2.polylines(image, [track.reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
        cv2.circle(image, tuple(int(c) for c in track[-1]), 2, colour, -1, cv2.LINE_AA)
    return image


def value_panel(
    values: np.ndarray, current: int, size: tuple[int, int], real_values: np.ndarray | None = None
) -> np.ndarray:
    """An RGB panel (height, width) plotting ``values`` per step, the current step marked."""
    h, w = size
    panel = np.full((h, w, 3), 255, np.uint8)
    curves = [values] + ([real_values] if real_values is not None and len(real_values) else [])
    finite = np.concatenate([c[np.isfinite(c)] for c in curves]) if curves else np.zeros(1)
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi - lo < 1e-6:
        lo, hi = lo - 1.0, hi + 1.0
    n = max(max(len(c) for c in curves), 2)
    pad = 14

    def xy(i: int, v: float) -> tuple[int, int]:
        return int(pad + i * (w - 2 * pad) / (n - 1)), int(h - pad - (v - lo) / (hi - lo) * (h - 2 * pad))

    cv2.rectangle(panel, (pad, pad), (w - pad, h - pad), (200, 200, 200), 1)
    if real_values is not None and len(real_values) > 1:
        pts = np.array([xy(i, v) for i, v in enumerate(real_values) if np.isfinite(v)], np.int32)
        for a, b in zip(pts[:-1:2], pts[1::2], strict=False):  # dashed
            cv2.line(panel, tuple(map(int, a)), tuple(map(int, b)), (150, 150, 150), 1, cv2.LINE_AA)
    pts = np.array([xy(i, v) for i, v in enumerate(values) if np.isfinite(v)], np.int32)
    if len(pts) > 1:
        cv2.polylines(panel, [pts.reshape(-1, 1, 2)], False, (0, 90, 200), 2, cv2.LINE_AA)
    if 0 <= current < len(values) and np.isfinite(values[current]):
        cv2.circle(panel, xy(current, float(values[current])), 4, (220, 30, 30), -1, cv2.LINE_AA)
    cv2.putText(panel, f"value {hi:.2f}", (pad, pad - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
    cv2.putText(panel, f"{lo:.2f}", (pad, h - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
    return panel


def plan_video_frames(
    videos: torch.Tensor,
    flows: torch.Tensor,
    values: torch.Tensor,
    *,
    real: torch.Tensor | None = None,
    real_values: torch.Tensor | None = None,
    scale: int = 4,
    title: str = "",
) -> list[np.ndarray]:
    """RGB frames (uint8 H'×W'×3) of a plan video; ``real`` T×V×3×S×S frames aligned with the plan's."""
    steps, length, views = videos.shape[:3]
    s = videos.shape[-1] * scale
    vals = values.detach().float().cpu().numpy()
    rvals = None if real_values is None else real_values.detach().float().cpu().numpy()
    out = []
    for t in range(steps):
        for i in range(length):
            cols = []
            for v in range(views):
                top = draw_tracks(frame_to_hwc(videos[t, i, v], scale), flows[t, v].transpose(0, 1), i, scale)
                j = t * length + i
                if real is not None and j < real.shape[0]:
                    bottom = frame_to_hwc(real[j, v], scale)
                else:
                    bottom = np.zeros((s, s, 3), np.uint8)
                cols.append(np.concatenate([top, bottom], axis=0))
            panel = value_panel(vals, t, (2 * s, max(s, 160)), rvals)
            frame = np.concatenate(cols + [panel], axis=1)
            label = f"{title} step {t + 1}/{steps} frame {i + 1}/{length}   top: plan   bottom: real"
            cv2.putText(
                frame, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA
            )
            out.append(frame)
    return out
