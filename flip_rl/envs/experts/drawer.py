"""Close a sliding drawer by pushing its front (its handle) with the fingertips of a tilted gripper.

LIBERO's ``Close`` on a cabinet drawer wants the slide joint's qpos strictly above the closed end of
its range (``WhiteCabinet``: qpos > 0.0, while the joint's limit is +0.01): the push goes on until the
joint reads past ``closed_qpos + PUSH_PAST`` (or the hand stalls), watching the joint, not the hand.

Why tilted: with the gripper pointing down, the hand must reach over the drawer to push it home and
the wrist (20 cm above the fingertips) hits the top of the cabinet above the bottom drawer, and the
palm hits the handle of the drawer above. Pointing the fingers along the push, the wrist stays 20 cm
behind the fingertips and the hand below the drawer above (measured on LIBERO-10 task 3).
"""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.controller import nearest_symmetric_yaw
from flip_rl.envs.experts.geometry import body_subtree, collision_geoms, geom_corners
from flip_rl.envs.experts.motion import CLOSE, Actions, Motion
from flip_rl.envs.experts.params import GRIPPER

PUSH_STANDOFF = 0.03  # fingertips start this far in front of the drawer's front (its handle) (m)
PUSH_HEIGHT = 0.45  # fingertips at this fraction of the drawer's height above its bottom
PUSH_PAST = 0.004  # push until the joint is this far past its closed value (m)
PUSH_LEAD = 0.03  # the push target runs this far ahead of the hand (m)
PUSH_SPEED = 0.5  # action cap while pushing (≈ 6 mm per step)
PUSH_MAX_STEPS = 160
PUSH_TILT = np.deg2rad(50)  # final push: gripper tilt from pointing down towards the push (rad)
FIRST_PUSH_TO = 0.075  # the first (pointing-down) push stops this far short of closed (m)
RETREAT = 0.06


def drawer_joint_state(motion: Motion, joint: str) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(qpos m, world slide axis (3,), drawer subtree AABB lo (3,), hi (3,)) of prismatic ``joint``."""
    sim = motion.scene.sim
    model, data = sim.model._model, sim.data._data
    j = model.joint(joint).id
    body = int(model.jnt_bodyid[j])
    corners = geom_corners(model, data, collision_geoms(model, body_subtree(model, body)))
    return float(data.qpos[model.jnt_qposadr[j]]), np.array(data.xaxis[j]), corners.min(0), corners.max(0)


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``angle`` rad about unit ``axis`` (3,) (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def push_drawer(motion: Motion, joint: str, until: float, tilt: float = 0.0) -> Actions:
    """Push the drawer of prismatic ``joint`` along its slide axis until its qpos exceeds ``until``.

    The gripper (closed, fingers closing across the push) is tilted by ``tilt`` rad from pointing
    down towards the push in free space above the drawer's front; it goes down in front of the
    drawer's front (its handle) at ``PUSH_HEIGHT`` of the drawer's height, pushes until the joint
    passes ``until`` or the hand stalls, backs off, rises and turns back to pointing down.
    """
    scene = motion.scene
    qpos, axis, lo, hi = drawer_joint_state(motion, joint)
    if qpos > until:
        return
    push_dir = axis / np.linalg.norm(axis)  # closing = increasing qpos = along +axis
    horizontal = np.array([push_dir[0], push_dir[1], 0.0])
    horizontal /= np.linalg.norm(horizontal)
    centre = (lo + hi) / 2
    extent = (hi - lo) / 2
    face = centre - push_dir * float(np.abs(push_dir) @ extent)  # the drawer's front (towards -axis)
    face[2] = lo[2] + PUSH_HEIGHT * (hi[2] - lo[2])
    tilt_rot = axis_rotation(np.cross(horizontal, [0.0, 0.0, 1.0]), tilt)
    approach = tilt_rot @ np.array([0.0, 0.0, -1.0])  # where the fingertips point
    tips = face - push_dir * PUSH_STANDOFF
    start = tips - approach * GRIPPER.fingertip_below_eef
    yaw = nearest_symmetric_yaw(float(np.arctan2(-horizontal[0], horizontal[1])))  # close across the push
    motion.grip = CLOSE
    motion.note("push_drawer", f"qpos={qpos:.3f} until={until:.3f} tilt={tilt:.2f} face={np.round(face, 3)}")
    above = start.copy()
    above[2] = max(scene.eef_pos()[2], hi[2] + 0.08)
    yield from motion.lift_to(above[2])
    yield from motion.move(above, yaw=yaw, tol=0.015, rot_tol=0.1, max_steps=150)
    motion.tilt = tilt_rot
    try:
        yield from motion.move(above, tol=0.015, rot_tol=0.1, max_steps=80)
        yield from motion.move(start, tol=0.006, rot_tol=0.1, max_steps=100, stall=8)
        line = start.copy()  # push along the straight line through the start
        history: list[float] = []
        for _ in range(PUSH_MAX_STEPS):
            q = scene.joint_qpos(joint)
            if q > until:
                motion.note("pushed", f"qpos={q:.4f}")
                break
            along = float((scene.eef_pos() - line) @ push_dir)
            history.append(along)
            if len(history) > 12 and history[-1] - history[-13] < 0.002:
                motion.note("push_stalled", f"qpos={q:.4f}")
                break
            yield motion.action(line + push_dir * (along + PUSH_LEAD), speed=PUSH_SPEED)
        yield from motion.move(scene.eef_pos() - horizontal * RETREAT, tol=0.01, rot_tol=0.2, max_steps=30)
        yield from motion.lift_to(scene.eef_pos()[2] + 0.06, max_steps=30)
    finally:
        motion.tilt = None


def close_drawer(motion: Motion, joint: str, closed_qpos: float = 0.0) -> Actions:
    """Push the drawer of prismatic ``joint`` (opening = negative qpos along its axis) shut.

    First pointing down, as far as the wrist clears the furniture above (``FIRST_PUSH_TO`` short of
    closed); then tilted by ``PUSH_TILT`` towards the push, fingertips on the handle, until the joint
    passes ``closed_qpos + PUSH_PAST``. The hand ends pointing down again, above the drawer.
    """
    yield from push_drawer(motion, joint, closed_qpos - FIRST_PUSH_TO, tilt=0.0)
    yield from push_drawer(motion, joint, closed_qpos + PUSH_PAST, tilt=PUSH_TILT)
    yield from motion.move(motion.scene.eef_pos(), tol=0.02, rot_tol=0.1, max_steps=40)
