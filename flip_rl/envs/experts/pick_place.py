"""Pick an object and place it: approach from above, grasp, lift (retry if it slipped), carry, lower,
release, retreat. Grasp and placement are functions of the scene, evaluated when they are needed."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flip_rl.envs.experts.controller import reachable_yaw, rot_z, yaw_gap
from flip_rl.envs.experts.grasps import PRE_OPEN_MARGIN, Grasp, box_grasp
from flip_rl.envs.experts.motion import CLOSE, OPEN, Actions, Motion
from flip_rl.envs.experts.placements import Placement
from flip_rl.envs.experts.scene import Scene

APPROACH_HEIGHT = 0.08  # hover this far above the grasp before descending (m)
TRAVEL_CLEARANCE = 0.06  # held object's bottom this far above the obstacles it crosses (m)
LIFT_CHECK = 0.025  # the object must have risen this much after lifting, else regrasp (m)
RETREAT_HEIGHT = 0.10
# a hand below the approach point is in a grasp's descent (in_descent) within these tolerances
DESCENT_SLACK = 0.005  # m beyond the open fingers' slack around the object, across the closing direction
DESCENT_ALONG = 0.03  # m from the grasp along the object (the fingers' length direction)
DESCENT_YAW = 0.15  # rad between the hand's yaw and the grasp's
PLACE_COLUMN = 0.02  # a held object within this far (m, xy) of its placement is above it (place)
CLOSING_COMMAND = 0.5  # a gripper command above this is closing on the object (a preshape stays below)


def travel_height(scene: Scene, exclude: tuple[str, ...] = ()) -> float:
    """Top of the tallest object in the scene except ``exclude`` (m)."""
    tops = [scene.box(n).top for n in scene.objects() if n not in exclude]
    return max(tops) if tops else 0.0


def in_descent(scene: Scene, grasp: Grasp) -> bool:
    """True if the hand stands where the descent to ``grasp`` passes: below the approach point, turned to the
    grasp's yaw, within ``DESCENT_ALONG`` of the grasp along the object and the object between its fingers:
    across the closing direction within the open fingers' slack plus ``DESCENT_SLACK``, or, fingers closing
    (``CLOSING_COMMAND``) and held apart by more than half the grasp's width, within that half-width plus
    ``DESCENT_SLACK``."""
    eef = scene.eef_pos()
    offset = eef[:2] - grasp.pos[:2]
    closing = np.array([np.cos(grasp.yaw), np.sin(grasp.yaw)])
    across = abs(float(offset @ closing))
    along = abs(float(offset @ np.array([-closing[1], closing[0]])))
    width = scene.gripper_width()
    if scene.gripper_command() < CLOSING_COMMAND:
        slack = max(width - grasp.width, 0.0) / 2
    else:
        slack = grasp.width / 2 if width > grasp.width / 2 else -1.0
    turned = yaw_gap(scene.eef_yaw(), grasp.yaw) < DESCENT_YAW
    below = grasp.pos[2] - 0.01 <= eef[2] <= grasp.pos[2] + APPROACH_HEIGHT - 0.01
    return below and turned and across <= slack + DESCENT_SLACK and along <= DESCENT_ALONG


def pick(
    motion: Motion,
    name: str,
    grasp_fn: Callable[[Scene, str], Grasp] = box_grasp,
    retries: int = 2,
    lift: float = 0.12,
) -> Actions:
    """Grasp ``name`` and lift it ``lift`` m; retries the grasp if the object did not come up."""
    scene = motion.scene
    for _attempt in range(retries + 1):
        grasp = grasp_fn(scene, name)
        above = grasp.pos + np.array([0.0, 0.0, APPROACH_HEIGHT])
        descend = True
        if in_descent(scene, grasp):
            # started mid-descent (an expert restarted there): going back up with the fingers beside the
            # object drags it along, so the grasp goes on from here; fingers already closing on it close on
            motion.yaw = grasp.yaw
            descend = scene.gripper_command() < CLOSING_COMMAND
            if descend:
                yield from motion.preshape(grasp.width + PRE_OPEN_MARGIN)
        else:
            motion.grip = OPEN
            if scene.eef_pos()[2] < above[2] - 0.02:
                yield from motion.lift_to(above[2])
            # travel level, then straight down: a diagonal descent sweeps the hand through containers' rims
            level = np.array([above[0], above[1], max(above[2], scene.eef_pos()[2])])
            yield from motion.move(level, yaw=grasp.yaw, tol=0.015, rot_tol=0.1, max_steps=150)
            yield from motion.move(above, tol=0.015, rot_tol=0.1, max_steps=60)
            yield from motion.preshape(grasp.width + PRE_OPEN_MARGIN)
            yield from motion.move(above, tol=0.005, rot_tol=0.05, max_steps=30, speed=0.5, stall=4)
        if descend:
            yield from motion.move(grasp.pos, tol=0.006, rot_tol=0.08, max_steps=80, speed=0.6, stall=6)
        z_before = scene.pos(name)[2]
        yield from motion.close_gripper()
        yield from motion.lift_to(grasp.pos[2] + lift, max_steps=60)
        if scene.pos(name)[2] - z_before > LIFT_CHECK:
            return
        yield from motion.open_gripper()
    return


def place(
    motion: Motion,
    name: str,
    placement_fn: Callable[[Scene], Placement],
    exclude_from_travel: tuple[str, ...] = (),
    release_wait: int = 0,
) -> Actions:
    """Carry the held ``name`` above its placement, lower it, release and retreat."""
    scene = motion.scene
    eef = scene.eef_pos()
    yaw0 = motion.yaw
    offset_local = rot_z(-yaw0) @ (scene.pos(name) - eef)  # object origin rel. eef, in the eef's yaw frame
    bottom_below_origin = scene.pos(name)[2] - scene.box(name).bottom
    target = placement_fn(scene)
    yaw = yaw0
    if target.align_yaw is not None:
        (narrow_yaw, _), _ = scene.box(name).horizontal_axes()
        yaw = reachable_yaw(yaw0 + (target.align_yaw - narrow_yaw), near=yaw0)
    offset = rot_z(yaw) @ offset_local

    def eef_for(bottom_z: float) -> np.ndarray:
        origin = np.array([target.origin_xy[0], target.origin_xy[1], bottom_z + bottom_below_origin])
        return origin - offset

    release = eef_for(target.bottom_z)
    release[2] = max(release[2], target.min_eef_z)
    obstacles = travel_height(scene, exclude=(name, *exclude_from_travel))
    carry_z = max(eef[2], release[2] + 0.10, obstacles + TRAVEL_CLEARANCE + (eef[2] - scene.box(name).bottom))

    def live(z: float):  # the object may have slipped in the grasp: aim its *current* origin at the target
        def target_now() -> np.ndarray:
            held = scene.pos(name) - scene.eef_pos()
            return np.array([target.origin_xy[0] - held[0], target.origin_xy[1] - held[1], z])

        return target_now

    over = (
        float(np.linalg.norm(scene.pos(name)[:2] - target.origin_xy)) < PLACE_COLUMN
        and yaw_gap(scene.eef_yaw(), yaw) < DESCENT_YAW
        and eef[2] > release[2]
    )
    if over:
        # started above the placement (an expert restarted there): lower from here, not from the carry height
        motion.yaw = yaw
        align_z = eef[2]
    else:
        yield from motion.lift_to(carry_z)
        carry = release.copy()
        carry[2] = carry_z
        yield from motion.move(carry, yaw=yaw, tol=0.012, rot_tol=0.06, max_steps=200)
        align_z = carry_z
    yield from motion.move(live(align_z), tol=0.005, rot_tol=0.06, max_steps=40, speed=0.5, stall=5)
    yield from motion.move(live(release[2]), tol=0.006, rot_tol=0.06, max_steps=100, speed=0.6, stall=6)
    yield from motion.hold(release_wait, release)
    yield from motion.open_gripper()
    yield from motion.lift_to(scene.eef_pos()[2] + RETREAT_HEIGHT, max_steps=40)


def pick_and_place(
    motion: Motion,
    name: str,
    placement_fn: Callable[[Scene], Placement],
    grasp_fn: Callable[[Scene, str], Grasp] = box_grasp,
    exclude_from_travel: tuple[str, ...] = (),
) -> Actions:
    """``pick`` then ``place``; the gripper stays closed in between. Started with ``name`` already in the
    hand (an expert restarted mid-task), it skips ``pick``."""
    if motion.scene.holds(name):
        yield from motion.finish_closing()
    else:
        yield from pick(motion, name, grasp_fn)
    motion.grip = CLOSE
    yield from place(motion, name, placement_fn, exclude_from_travel)
