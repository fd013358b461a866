"""Close a sliding drawer by pushing its front face with the closed gripper."""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.geometry import body_subtree, collision_geoms, geom_corners
from flip_rl.envs.experts.motion import CLOSE, Actions, Motion

PUSH_STANDOFF = 0.03  # start this far in front of the drawer's front face (m)
PUSH_OVERTRAVEL = 0.02  # push this far past the closed position (m)


def drawer_joint_state(motion: Motion, joint: str) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(qpos m, world slide axis (3,), drawer subtree AABB lo (3,), hi (3,)) of prismatic ``joint``."""
    sim = motion.scene.sim
    model, data = sim.model._model, sim.data._data
    j = model.joint(joint).id
    body = int(model.jnt_bodyid[j])
    corners = geom_corners(model, data, collision_geoms(model, body_subtree(model, body)))
    return float(data.qpos[model.jnt_qposadr[j]]), np.array(data.xaxis[j]), corners.min(0), corners.max(0)


def close_drawer(motion: Motion, joint: str, closed_qpos: float = 0.0) -> Actions:
    """Push the drawer of prismatic ``joint`` (opening = negative qpos along its axis) shut.

    The fingertips go in front of the face the drawer opens towards, at the drawer's mid-height,
    then move along the slide axis until the joint reaches ``closed_qpos``.
    """
    scene = motion.scene
    qpos, axis, lo, hi = drawer_joint_state(motion, joint)
    push_dir = axis / np.linalg.norm(axis)  # closing = increasing qpos = along +axis
    centre = (lo + hi) / 2
    extent = (hi - lo) / 2
    face = centre - push_dir * float(np.abs(push_dir) @ extent)  # the front face (towards -axis)
    z = lo[2] + 0.6 * (hi[2] - lo[2])
    start = face - push_dir * PUSH_STANDOFF
    start[2] = z + 0.012  # eef is ~1.2 cm above the fingertips
    motion.grip = CLOSE
    above = start.copy()
    above[2] = max(scene.eef_pos()[2], hi[2] + 0.06)
    yield from motion.lift_to(above[2])
    yield from motion.move(above, yaw=float(np.arctan2(push_dir[0], -push_dir[1])), tol=0.01, max_steps=150)
    yield from motion.move(start, tol=0.008, max_steps=80, stall=6)
    travel = (closed_qpos - qpos) + PUSH_STANDOFF + PUSH_OVERTRAVEL
    end = start + push_dir * travel
    yield from motion.move(end, tol=0.008, max_steps=120, speed=0.7, stall=8)
    back = scene.eef_pos() - push_dir * 0.05
    yield from motion.move(back, tol=0.01, max_steps=30)
