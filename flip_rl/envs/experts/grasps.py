"""Top-down grasps from collision-geom boxes: where the end-effector goes and how it is turned.

A box is grasped at its geometric centre, closing across its narrow horizontal side; the fingertips
(~1.2 cm below ``robot0_eef_pos``) stay above the support surface. A mug is grasped by its wall on the
side away from its handle (its body is wider than the open gripper).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flip_rl.envs.experts.clearance import clear_offset
from flip_rl.envs.experts.controller import nearest_symmetric_yaw
from flip_rl.envs.experts.geometry import body_subtree, collision_geoms, geom_corners
from flip_rl.envs.experts.params import GRIPPER
from flip_rl.envs.experts.scene import Scene

TIP_CLEARANCE = 0.004  # fingertips this far above the object's bottom (m)
PRE_OPEN_MARGIN = 0.02  # fingers open to the object's width plus this before the descent (m)


@dataclass
class Grasp:
    """End-effector grasp pose: ``pos`` (3,) m and gripper ``yaw`` (rad); ``width`` object width (m)."""

    pos: np.ndarray
    yaw: float
    width: float


def closing_yaw(axis_yaw: float) -> float:
    """Gripper yaw whose fingers close along the horizontal direction ``axis_yaw`` (rad)."""
    return nearest_symmetric_yaw(axis_yaw)


def box_grasp(scene: Scene, name: str, depth: float | None = None, avoid: bool = True) -> Grasp:
    """Grasp object ``name`` at its box centre across the narrow side.

    ``depth``: if given, the fingertips go this far below the box top instead of to the centre.
    ``avoid``: slide the grasp along the object's long side (and within the fingers' slack) away
    from neighbours the fingers or the palm would hit.
    """
    box = scene.box(name)
    (narrow_yaw, narrow_half), (_, wide_half) = box.horizontal_axes()
    z = box.center[2] if depth is None else box.top - depth + GRIPPER.fingertip_below_eef
    z = max(z, box.bottom + GRIPPER.fingertip_below_eef + TIP_CLEARANCE)
    pos = np.array([box.center[0], box.center[1], z])
    yaw = closing_yaw(narrow_yaw)
    width = 2 * narrow_half
    if avoid:
        along = max(wide_half - 0.02, 0.0)
        pos[:2] += clear_offset(scene, name, pos, yaw, width + PRE_OPEN_MARGIN, along=along, across=0.006)
    return Grasp(pos=pos, yaw=yaw, width=width)


def mug_body_and_handle(scene: Scene, name: str) -> tuple[np.ndarray, float, np.ndarray]:
    """(cup axis xy (2,), cup radius m, unit handle direction xy (2,)) of a mug.

    The box's wide horizontal axis is the handle axis. The cup wall is many small geoms and the
    handle a few, so the median of the geom centres lies near the cup axis: the handle is on the
    side of the box centre away from it. The cup axis is the box centre moved away from the handle
    by (wide − narrow) half-extents (the cup is round).
    """
    box = scene.box(name)
    (_, narrow_half), (wide_yaw, wide_half) = box.horizontal_axes()
    axis = np.array([np.cos(wide_yaw), np.sin(wide_yaw)])
    model, data = scene.sim.model._model, scene.sim.data._data
    geoms = collision_geoms(model, body_subtree(model, scene.body_id(name)))
    median = np.median(np.asarray(data.geom_xpos[geoms])[:, :2], axis=0)
    side = np.sign(np.dot(box.center[:2] - median, axis)) or 1.0
    handle_dir = axis * side
    centre = box.center[:2] - handle_dir * (wide_half - narrow_half)
    return centre, narrow_half, handle_dir


def mug_rim_grasp(scene: Scene, name: str, depth: float = 0.03) -> Grasp:
    """Grasp a mug's wall opposite its handle, fingers straddling the wall and closing along the
    handle axis (the open gripper is narrower than the cup; the palm then lies along the handle)."""
    box = scene.box(name)
    centre, radius, handle_dir = mug_body_and_handle(scene, name)
    wall = centre - handle_dir * (radius - 0.006)
    z = box.top - depth + GRIPPER.fingertip_below_eef
    yaw = closing_yaw(float(np.arctan2(handle_dir[1], handle_dir[0])))
    return Grasp(pos=np.array([wall[0], wall[1], z]), yaw=yaw, width=GRIPPER.max_opening)


def bowl_rim_grasp(scene: Scene, name: str, depth: float = 0.02) -> Grasp:
    """Grasp a round container wider than the gripper by its wall on the side facing the robot (-x)."""
    box = scene.box(name)
    (_, radius), _ = box.horizontal_axes()
    wall = box.center[:2] + np.array([-(radius - 0.006), 0.0])
    z = box.top - depth + GRIPPER.fingertip_below_eef
    return Grasp(pos=np.array([wall[0], wall[1], z]), yaw=closing_yaw(np.pi), width=GRIPPER.max_opening)


def body_axis_grasp(scene: Scene, name: str, depth: float = 0.05) -> Grasp:
    """Grasp a round-bodied object with a handle and a spout (a moka pot) around its body, at its body
    origin (the body axis), fingers closing across the handle-spout axis, wide open.

    The collision box is widened by the handle and spout along one axis; across the other the body
    fits the open gripper.
    """
    box = scene.box(name)
    (narrow_yaw, _), _ = box.horizontal_axes()
    origin = scene.pos(name)
    z = box.top - depth + GRIPPER.fingertip_below_eef
    return Grasp(
        pos=np.array([origin[0], origin[1], z]), yaw=closing_yaw(narrow_yaw), width=GRIPPER.max_opening
    )


def mug_handle_grasp(scene: Scene, name: str, depth: float = 0.035) -> Grasp:
    """Grasp a mug by the outer bar of its handle from above, fingers closing across the handle's
    plane; the hand then stays on the handle's side of the cup (for side entries into a box).

    Handle geoms are the collision geoms lying beyond the cup wall along the handle direction; the
    fingertips go ``depth`` below the handle's top.
    """
    centre, radius, handle_dir = mug_body_and_handle(scene, name)
    model, data = scene.sim.model._model, scene.sim.data._data
    geoms = collision_geoms(model, body_subtree(model, scene.body_id(name)))
    corners = geom_corners(model, data, geoms).reshape(len(geoms), 8, 3)
    reach = (corners[:, :, :2] - centre) @ handle_dir  # (n, 8) distance along the handle direction
    handle = reach.max(axis=1) > radius + 0.01
    if not np.any(handle):
        return mug_rim_grasp(scene, name)
    outer = float(reach[handle].max())
    top = float(corners[handle][:, :, 2].max())
    xy = centre + handle_dir * (outer - 0.009)
    z = top - depth + GRIPPER.fingertip_below_eef
    side = np.array([-handle_dir[1], handle_dir[0]])
    lateral = corners[handle][:, :, :2].reshape(-1, 2) @ side
    width = float(lateral.max() - lateral.min())
    yaw = closing_yaw(float(np.arctan2(side[1], side[0])))
    return Grasp(pos=np.array([xy[0], xy[1], z]), yaw=yaw, width=width)
