"""Neighbour-aware grasp placement: slide a grasp so the fingers and the palm miss nearby objects.

Footprints are xy rectangles: each fingertip (open around the object), and the palm (21 cm across
the fingers, 7 cm along them) where a neighbour is taller than the palm's underside.
"""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.params import GRIPPER
from flip_rl.envs.experts.scene import Scene

FINGER_HALF = np.array([0.011, 0.012])  # fingertip footprint half-sizes (along closing, across), m
PALM_HALF = np.array([0.105, 0.035])  # palm footprint half-sizes (along closing, across), m
PALM_ABOVE_EEF = 0.023  # the palm's underside sits this far above robot0_eef_pos (m)
ENOUGH = 0.02  # clearance beyond this does not count (m)


def footprint_clearance(centre: np.ndarray, axes: np.ndarray, half: np.ndarray, boxes: list) -> float:
    """Smallest xy gap (m; negative = depth of overlap) between a rectangle and AABBs ``(lo, hi)``.

    ``axes`` (2, 2): the rectangle's unit axes as rows; ``half`` (2,): its half-sizes along them.
    """
    corners = np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * half
    pts = centre + corners @ axes
    rlo, rhi = pts.min(axis=0), pts.max(axis=0)
    best = np.inf
    for lo, hi in boxes:
        gap = np.maximum(np.maximum(lo - rhi, rlo - hi), 0.0)
        if np.any(gap > 0):
            best = min(best, float(np.linalg.norm(gap)))
        else:
            best = min(best, -float(np.min(np.minimum(rhi, hi) - np.maximum(rlo, lo))))
    return best


def clear_offset(
    scene: Scene, name: str, pos: np.ndarray, yaw: float, open_width: float, along: float, across: float
) -> np.ndarray:
    """xy offset (2,) within ±``along`` (across the fingers' closing axis) and ±``across`` (along it)
    that maximises the clearance of fingers and palm to every other object, for a grasp of ``name``
    at ``pos`` (3,) with gripper ``yaw`` and fingers opened to ``open_width`` (m)."""
    close_dir = np.array([np.cos(yaw), np.sin(yaw)])
    long_dir = np.array([-close_dir[1], close_dir[0]])
    axes = np.stack([close_dir, long_dir])
    tip_z = pos[2] - GRIPPER.fingertip_below_eef
    palm_z = pos[2] + PALM_ABOVE_EEF
    finger_boxes, palm_boxes = [], []
    for other in scene.objects():
        if other == name:
            continue
        corners = scene.box(other).corners()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        if hi[2] > tip_z:
            finger_boxes.append((lo[:2], hi[:2]))
        if hi[2] > palm_z:
            palm_boxes.append((lo[:2], hi[:2]))
    finger_off = min(open_width, GRIPPER.max_opening) / 2 + FINGER_HALF[0]

    def clearance(offset: np.ndarray) -> float:
        c = pos[:2] + offset
        fingers = min(
            footprint_clearance(c + sign * finger_off * close_dir, axes, FINGER_HALF, finger_boxes)
            for sign in (-1, 1)
        )
        palm = footprint_clearance(c, axes, PALM_HALF, palm_boxes)
        return min(fingers, palm, ENOUGH)

    best, best_score = np.zeros(2), clearance(np.zeros(2))
    for a in np.linspace(-along, along, 9):
        for b in np.linspace(-across, across, 3):
            off = a * long_dir + b * close_dir
            score = clearance(off) - 0.05 * float(np.linalg.norm(off))  # prefer the centre on ties
            if score > best_score + 1e-4:
                best, best_score = off, score
    return best
