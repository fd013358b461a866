"""Writing pictures and videos: RGB uint8 H×W×3 frames → PNG / mp4 (OpenCV's mp4v), atomically; a tensor's
3×H×W frame → such an array (:func:`frame_to_hwc`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from flip_rl.errors import InputError
from flip_rl.io import atomic_path

if TYPE_CHECKING:
    import torch


def frame_to_hwc(frame: torch.Tensor, scale: int = 1) -> np.ndarray:
    """One RGB frame as the tensors hold it, 3×H×W (uint8 values; any device), → the RGB uint8 array the
    writers take, (scale·H)×(scale·W)×3, each pixel repeated as a scale×scale block (nearest neighbour)."""
    img = np.ascontiguousarray(frame.permute(1, 2, 0).cpu().numpy().astype(np.uint8))
    if scale == 1:
        return img
    return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def write_mp4(path: str | os.PathLike, frames: list[np.ndarray], fps: float = 8) -> Path:
    """Write RGB frames (each H×W×3 uint8, same size) as an mp4, atomically."""
    path = Path(path)
    if not frames:
        raise InputError(f"cannot write video {path}: no frames")
    h, w = frames[0].shape[:2]
    with atomic_path(path) as tmp:
        video_tmp = tmp.with_suffix(".mp4")
        writer = cv2.VideoWriter(str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise InputError(f"cannot write video {path} (OpenCV has no mp4v encoder here); use a .png")
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(video_tmp, tmp)
    return path


def write_png(path: str | os.PathLike, frame: np.ndarray) -> Path:
    """One RGB frame (H×W×3 uint8) as a PNG, atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
        if not ok:
            raise InputError(f"cannot encode PNG for {path}")
        tmp.write_bytes(buf.tobytes())
    return path
