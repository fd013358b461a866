"""Close a hinged door (about a vertical axis) by sweeping the hand around the hinge against its
outer face.

LIBERO's ``Close`` on a ``Microwave`` wants its door joint ``microwave_1_microjoint`` (hinge about
world z, range [-2.094, 0] rad, open at about -1.4 to -2.0) at qpos > -0.005: the hand pushes until
the joint reads within ``CLOSE_SLACK`` of closed, the push target ``AHEAD`` into the door.
The hand points down, its wide side along the door, wholly below the door's top, and at ``PUSH_RADIUS`` of
its length from the hinge (clear of the handle at the door's free end).
"""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.controller import HOME_YAW, nearest_symmetric_yaw, rot_z
from flip_rl.envs.experts.geometry import body_subtree, collision_geoms, geom_corners
from flip_rl.envs.experts.motion import CLOSE, Actions, Motion
from flip_rl.envs.experts.params import GRIPPER

PUSH_RADIUS = 0.45  # push at this fraction of the door's length from the hinge
HAND_HALF = 0.036  # the hand's half thickness across its closing axis (m)
HAND_HEIGHT = 0.126 + 0.012  # fingertips to the top of the hand (gripper0 meshes) (m)
CLEARANCE = 0.012  # start this far off the door's outer face (m)
AHEAD = 0.03  # while pushing, the target lies this far inside the door's outer face (m)
SLOW_AHEAD = 0.015
SNAP_WITHIN = 0.1  # within this (rad) of closed, aim at the closed door
CLOSE_SLACK = 0.002  # stop this close (rad) to the closed angle
SPEED = 0.5
SLOW_WITHIN = 0.4  # within this (rad) of closed: push slowly
SLOW_SPEED = 0.25
SETTLE_STEPS = 8  # hold the door shut this long before backing off
MAX_STEPS = 220
STALL_STEPS = 25
ABOVE = 0.06


def door_state(motion: Motion, joint: str) -> tuple[float, np.ndarray, float, float, np.ndarray, np.ndarray]:
    """(qpos rad, hinge anchor (3,), hinge axis z sign, door length m, door direction (2,) unit, panel
    corners (8, 3)). The panel is the door's largest collision geom (a handle would bias a mean); the
    door direction is the panel's long horizontal axis, pointing away from the hinge."""
    sim = motion.scene.sim
    model, data = sim.model._model, sim.data._data
    j = model.joint(joint).id
    body = int(model.jnt_bodyid[j])
    geoms = collision_geoms(model, body_subtree(model, body))
    anchor = np.array(data.xanchor[j], dtype=np.float64)
    corners = geom_corners(model, data, geoms)
    length = float(np.linalg.norm(corners[:, :2] - anchor[:2], axis=1).max())
    panel = max(geoms, key=lambda g: float(np.prod(model.geom_aabb[g][3:])))
    axes = np.asarray(data.geom_xmat[panel], dtype=np.float64).reshape(3, 3)
    half = np.asarray(model.geom_aabb[panel][3:], dtype=np.float64)
    long_axis = axes[:2, int(np.argmax(half * np.linalg.norm(axes[:2, :], axis=0)))]
    u = long_axis / np.linalg.norm(long_axis)
    if u @ (np.asarray(data.geom_xpos[panel][:2]) - anchor[:2]) < 0:
        u = -u
    return (
        float(data.qpos[model.jnt_qposadr[j]]),
        anchor,
        float(np.sign(data.xaxis[j][2])),
        length,
        u,
        geom_corners(model, data, [panel]),
    )


def close_door(motion: Motion, joint: str, closed_qpos: float = 0.0) -> Actions:
    """Swing the door of vertical hinge ``joint`` to ``closed_qpos`` by pushing its outer face."""
    scene = motion.scene
    q0, anchor, axis_z, length, u0, panel = door_state(motion, joint)
    if abs(closed_qpos - q0) <= CLOSE_SLACK:
        return
    close_sign = np.sign(closed_qpos - q0)

    def frame(q: float) -> tuple[np.ndarray, np.ndarray]:
        """(door direction u, closing motion direction t) at joint angle q, both (2,)."""
        rot = rot_z(axis_z * (q - q0))[:2, :2]
        u = rot @ u0
        return u, close_sign * axis_z * np.array([-u[1], u[0]])

    radius = PUSH_RADIUS * length
    u, t = frame(q0)
    outer = float(np.max(-((panel[:, :2] - anchor[:2]) @ t)))  # the panel's outer face behind the hinge
    start_offset = outer + HAND_HALF + CLEARANCE
    lo_z, hi_z = panel[:, 2].min(), panel[:, 2].max()
    # the whole hand below the door's top (riding on the top edge, it drags the door open on retreat)
    z = min((lo_z + hi_z) / 2, hi_z - HAND_HEIGHT - 0.008) + GRIPPER.fingertip_below_eef
    z = max(z, lo_z + 0.02 + GRIPPER.fingertip_below_eef)
    # the hand turns with the door: of the two symmetric start yaws, the one whose sweep is centred
    # on the home yaw (the wrist's last joint has ±2.9 rad)
    sweep = axis_z * (closed_qpos - q0)
    yaw0 = nearest_symmetric_yaw(float(np.arctan2(u[1], u[0])), reference=HOME_YAW - sweep / 2)

    def target(q: float, offset: float) -> np.ndarray:
        u, t = frame(q)
        xy = anchor[:2] + radius * u - offset * t
        return np.array([xy[0], xy[1], z])

    motion.grip = CLOSE
    motion.note("close_door", f"q={q0:.3f} length={length:.3f} outer={outer:.3f}")
    start = target(q0, start_offset)
    high = max(scene.eef_pos()[2], hi_z + ABOVE + GRIPPER.fingertip_below_eef)
    yield from motion.lift_to(high)
    yield from motion.move(np.array([start[0], start[1], high]), yaw=yaw0, tol=0.012, max_steps=150)
    yield from motion.move(start, tol=0.008, max_steps=80, stall=8)
    best, since = q0, 0
    for _ in range(MAX_STEPS):
        q = scene.joint_qpos(joint)
        if close_sign * (closed_qpos - q) <= CLOSE_SLACK:
            motion.note("door_closed", f"q={q:.4f}")
            break
        if close_sign * (q - best) > 0.005:
            best, since = q, 0
        else:
            since += 1
            if since > STALL_STEPS:
                motion.note("door_stalled", f"q={q:.4f}")
                break
        # the target: the hand's place on the door as it is now, pushed AHEAD into it; near closed,
        # slower and never past the closed door, so the light door does not slam and bounce open
        near_closed = close_sign * (closed_qpos - q) < SLOW_WITHIN
        ahead = SLOW_AHEAD if near_closed else AHEAD
        q_t = closed_qpos if close_sign * (closed_qpos - q) < SNAP_WITHIN else q
        motion.yaw = yaw0 + axis_z * (q - q0)  # the hand lies flat on the door as it is now
        yield motion.action(
            target(q_t, outer + HAND_HALF - ahead), speed=SLOW_SPEED if near_closed else SPEED
        )
    closed_target = target(closed_qpos, outer + HAND_HALF - SLOW_AHEAD)
    yield from motion.hold(SETTLE_STEPS, closed_target)
    _, t = frame(scene.joint_qpos(joint))
    back = scene.eef_pos() - np.array([t[0], t[1], 0.0]) * 0.05
    yield from motion.move(back, tol=0.01, rot_tol=0.2, max_steps=30, speed=SLOW_SPEED)
    yield from motion.lift_to(scene.eef_pos()[2] + 0.08, max_steps=30)
    motion.yaw = nearest_symmetric_yaw(motion.yaw)
