"""Turn a knob (a hinge about the vertical) by grasping its ridge and twisting the wrist.

LIBERO's ``TurnOn`` on a ``FlatStove`` wants its knob joint ``flat_stove_1_button`` (hinge about
world z at the knob's centre, range [-0.005, 2.1] rad) at qpos >= 0.5; positive = counter-clockwise
seen from above, i.e. increasing gripper yaw. The knob is a flat disk with a raised ridge across its
centre: the fingers close across the ridge, centred on the hinge, so twisting the hand about its own
axis turns the knob without pulling on the hinge.
"""

from __future__ import annotations

import numpy as np

from flip_rl.envs.experts.controller import HOME_YAW, nearest_symmetric_yaw
from flip_rl.envs.experts.geometry import body_subtree, collision_geoms, geom_corners
from flip_rl.envs.experts.motion import Actions, Motion
from flip_rl.envs.experts.params import GRIPPER

RIDGE_BAND = 0.02  # geoms whose top is within this of the knob's top form the ridge (m)
TIP_ABOVE_BASE = 0.006  # fingertips this far above the top of the knob's disk (m)
TURN_PAST = 0.25  # turn this far past the wanted angle (rad): the knob springs back a little on release
TURN_STEP = 0.35  # the yaw target leads the hand by at most this much (rad) while turning
APPROACH = 0.07


def knob_state(motion: Motion, joint: str) -> tuple[float, np.ndarray, float, float, float]:
    """(qpos rad, hinge anchor (3,), ridge yaw rad (its narrow side), disk top z, ridge top z)."""
    sim = motion.scene.sim
    model, data = sim.model._model, sim.data._data
    j = model.joint(joint).id
    body = int(model.jnt_bodyid[j])
    geoms = collision_geoms(model, body_subtree(model, body))
    corners = geom_corners(model, data, geoms).reshape(len(geoms), 8, 3)
    tops = corners[:, :, 2].max(axis=1)
    ridge = corners[tops > tops.max() - RIDGE_BAND].reshape(-1, 3)
    rot = np.asarray(data.xmat[body], dtype=np.float64).reshape(3, 3)
    local = ridge @ rot  # ridge corners in the knob's frame (its hinge axis is world z)
    ext = local.max(axis=0) - local.min(axis=0)
    narrow = rot[:, 0] if ext[0] < ext[1] else rot[:, 1]
    disk_top = float(np.min(tops))
    return (
        float(data.qpos[model.jnt_qposadr[j]]),
        np.array(data.xanchor[j], dtype=np.float64),
        float(np.arctan2(narrow[1], narrow[0])),
        disk_top,
        float(tops.max()),
    )


def turn_knob(motion: Motion, joint: str, until: float, max_turn: float = 1.2) -> Actions:
    """Grasp the knob of hinge ``joint`` and turn it (counter-clockwise) until its qpos >= ``until``.

    The hand turns by at most ``max_turn`` rad; then it opens and rises. The grasp yaw is the one of
    the two symmetric choices that keeps the twist closest to the robot's home yaw.
    """
    scene = motion.scene
    q0, anchor, ridge_yaw, disk_top, ridge_top = knob_state(motion, joint)
    if q0 >= until:
        return
    want = until + TURN_PAST - q0
    yaw0 = nearest_symmetric_yaw(ridge_yaw, reference=HOME_YAW - want / 2)
    grasp = np.array([anchor[0], anchor[1], disk_top + TIP_ABOVE_BASE + GRIPPER.fingertip_below_eef])
    above = grasp + np.array([0.0, 0.0, APPROACH + max(ridge_top - disk_top, 0.0)])
    motion.note("turn_knob", f"q={q0:.3f} until={until:.2f} yaw0={yaw0:.2f}")
    yield from motion.open_gripper(4)
    yield from motion.lift_to(max(scene.eef_pos()[2], above[2]))
    yield from motion.move(
        np.array([above[0], above[1], max(scene.eef_pos()[2], above[2])]),
        yaw=yaw0,
        tol=0.012,
        rot_tol=0.06,
        max_steps=150,
    )
    yield from motion.move(above, tol=0.008, rot_tol=0.05, max_steps=60)
    yield from motion.move(grasp, tol=0.005, rot_tol=0.05, max_steps=80, speed=0.5, stall=6)
    yield from motion.close_gripper()
    for _ in range(120):
        q = scene.joint_qpos(joint)
        if q >= until + TURN_PAST or motion.yaw >= yaw0 + max_turn:
            break
        yaw_now = motion.yaw + (scene.eef_yaw() - motion.yaw + np.pi) % (2 * np.pi) - np.pi
        motion.yaw = min(yaw_now + TURN_STEP, yaw0 + max_turn)
        yield motion.action(grasp)
    motion.note("turned", f"q={scene.joint_qpos(joint):.3f}")
    yield from motion.open_gripper()
    yield from motion.lift_to(above[2], max_steps=40)
