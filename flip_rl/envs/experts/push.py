"""Push something along a straight line with the closed fingertips, gripper optionally tilted.

Tilted by ``tilt`` from pointing down towards the push, the fingertips lead the hand: at 50° they are
~1.2 cm ahead of the hand's lowest front edge, and the hand's front slopes back above it, so the
fingertips can reach into an opening (a cabinet, a microwave) the hand must stay out of, and the wrist
stays behind and low (measured on LIBERO-10 tasks 3 and 9).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flip_rl.envs.experts.controller import nearest_symmetric_yaw
from flip_rl.envs.experts.motion import CLOSE, Actions, Motion
from flip_rl.envs.experts.params import GRIPPER

PUSH_STANDOFF = 0.03  # fingertips start this far before the contact point (m)
PUSH_LEAD = 0.03  # the push target runs this far ahead of the hand (m)
PUSH_SPEED = 0.5  # action cap while pushing (≈ 6 mm per step)
PUSH_MAX_STEPS = 160
STALL_STEPS = 12  # stop when the hand advanced less than 2 mm in this many steps
RETREAT = 0.06
CLEAR_ABOVE = 0.08  # approach the start from this far above it (m)


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``angle`` rad about unit ``axis`` (3,) (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def push_along(
    motion: Motion,
    contact: np.ndarray,
    direction: np.ndarray,
    done: Callable[[], bool],
    tilt: float = 0.0,
    approach_z: float | None = None,
    name: str = "push",
) -> Actions:
    """Push at world point ``contact`` (3,) along horizontal ``direction`` until ``done()`` or a stall.

    The closed gripper, fingers closing across the push, tilts by ``tilt`` rad towards the push at
    ``approach_z`` (default: 8 cm above the start), goes down to ``PUSH_STANDOFF`` before the contact,
    pushes, backs off ``RETREAT``, rises and ends pointing down again.
    """
    scene = motion.scene
    push_dir = np.array([direction[0], direction[1], 0.0], dtype=np.float64)
    push_dir /= np.linalg.norm(push_dir)
    tilt_rot = axis_rotation(np.cross(push_dir, [0.0, 0.0, 1.0]), tilt)
    tips_dir = tilt_rot @ np.array([0.0, 0.0, -1.0])  # where the fingertips point
    start = np.asarray(contact, dtype=np.float64) - push_dir * PUSH_STANDOFF
    start = start - tips_dir * GRIPPER.fingertip_below_eef
    # fingers close across the push; of the two symmetric yaws, the one nearest the current one
    yaw = nearest_symmetric_yaw(float(np.arctan2(-push_dir[0], push_dir[1])), reference=motion.yaw)
    motion.grip = CLOSE
    motion.note(name, f"contact={np.round(contact, 3)} tilt={tilt:.2f}")
    above = start.copy()
    above[2] = max(scene.eef_pos()[2], start[2] + CLEAR_ABOVE if approach_z is None else approach_z)
    yield from motion.lift_to(above[2])
    yield from motion.move(above, yaw=yaw, tol=0.015, rot_tol=0.1, max_steps=150)
    motion.tilt = tilt_rot
    try:
        yield from motion.move(above, tol=0.015, rot_tol=0.1, max_steps=80)
        yield from motion.move(start, tol=0.006, rot_tol=0.1, max_steps=100, stall=8)
        history: list[float] = []
        for _ in range(PUSH_MAX_STEPS):
            if done():
                motion.note("pushed")
                break
            along = float((scene.eef_pos() - start) @ push_dir)
            history.append(along)
            if len(history) > STALL_STEPS and history[-1] - history[-STALL_STEPS - 1] < 0.002:
                motion.note("push_stalled")
                break
            yield motion.action(start + push_dir * (along + PUSH_LEAD), speed=PUSH_SPEED)
        yield from motion.move(scene.eef_pos() - push_dir * RETREAT, tol=0.01, rot_tol=0.2, max_steps=30)
        yield from motion.lift_to(scene.eef_pos()[2] + 0.06, max_steps=30)
    finally:
        motion.tilt = None
