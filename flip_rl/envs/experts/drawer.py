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

from flip_rl.envs.experts.geometry import body_subtree, collision_geoms, geom_corners
from flip_rl.envs.experts.motion import Actions, Motion
from flip_rl.envs.experts.params import GRIPPER
from flip_rl.envs.experts.push import push_along

PUSH_HEIGHT = 0.45  # fingertips at this fraction of the drawer's height above its bottom
PUSH_PAST = 0.004  # push until the joint is this far past its closed value (m)
PUSH_TILT = np.deg2rad(50)  # final push: gripper tilt from pointing down towards the push (rad)
FIRST_PUSH_TO = 0.075  # the first (pointing-down) push stops this far short of closed (m)


def drawer_joint_state(motion: Motion, joint: str) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(qpos m, world slide axis (3,), drawer subtree AABB lo (3,), hi (3,)) of prismatic ``joint``."""
    sim = motion.scene.sim
    model, data = sim.model._model, sim.data._data
    j = model.joint(joint).id
    body = int(model.jnt_bodyid[j])
    corners = geom_corners(model, data, collision_geoms(model, body_subtree(model, body)))
    return float(data.qpos[model.jnt_qposadr[j]]), np.array(data.xaxis[j]), corners.min(0), corners.max(0)


def push_drawer(motion: Motion, joint: str, until: float, tilt: float = 0.0) -> Actions:
    """Push the drawer of prismatic ``joint`` along its slide axis until its qpos exceeds ``until``.

    The fingertips push the drawer's front (its handle) at ``PUSH_HEIGHT`` of the drawer's height,
    the gripper tilted by ``tilt`` rad towards the push (see :func:`push_along`).
    """
    scene = motion.scene
    qpos, axis, lo, hi = drawer_joint_state(motion, joint)
    if qpos > until:
        return
    push_dir = axis / np.linalg.norm(axis)  # closing = increasing qpos = along +axis
    centre = (lo + hi) / 2
    extent = (hi - lo) / 2
    face = centre - push_dir * float(np.abs(push_dir) @ extent)  # the drawer's front (towards -axis)
    face[2] = lo[2] + PUSH_HEIGHT * (hi[2] - lo[2])
    motion.note("push_drawer", f"qpos={qpos:.3f} until={until:.3f}")
    yield from push_along(
        motion,
        face,
        push_dir,
        lambda: scene.joint_qpos(joint) > until,
        tilt=tilt,
        approach_z=hi[2] + 0.08 + GRIPPER.fingertip_below_eef,
        name="push_drawer",
    )


def close_drawer(motion: Motion, joint: str, closed_qpos: float = 0.0) -> Actions:
    """Push the drawer of prismatic ``joint`` (opening = negative qpos along its axis) shut.

    First pointing down, as far as the wrist clears the furniture above (``FIRST_PUSH_TO`` short of
    closed); then tilted by ``PUSH_TILT`` towards the push, fingertips on the handle, until the joint
    passes ``closed_qpos + PUSH_PAST``. The hand ends pointing down again, above the drawer.
    """
    yield from push_drawer(motion, joint, closed_qpos - FIRST_PUSH_TO, tilt=0.0)
    yield from push_drawer(motion, joint, closed_qpos + PUSH_PAST, tilt=PUSH_TILT)
    yield from motion.move(motion.scene.eef_pos(), tol=0.02, rot_tol=0.1, max_steps=40)
