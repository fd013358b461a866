"""Put a held object into a box-like region through its side opening (a microwave), not from above.

The region's opening is its face towards the object's start. The object is carried level in front
of the opening, at its release height, and moved in until the hand (which must stay outside: the
box's top is too low for it) is ``HAND_MARGIN`` before the opening; it is released there, then pushed
further in by its nearest part with the tilted fingertips (:func:`push_along`) until its whole body
is ``INSIDE_MARGIN`` past the opening (a door can then close in front of it).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flip_rl.envs.experts.geometry import collision_geoms, geom_corners, world_aabb
from flip_rl.envs.experts.grasps import Grasp, mug_handle_grasp
from flip_rl.envs.experts.motion import CLOSE, Actions, Motion
from flip_rl.envs.experts.pick_place import TRAVEL_CLEARANCE, pick, travel_height
from flip_rl.envs.experts.placements import RELEASE_CLEARANCE
from flip_rl.envs.experts.push import push_along
from flip_rl.envs.experts.scene import Scene

HAND_MARGIN = 0.012  # the hand stays this far before the opening (m)
INSIDE_MARGIN = 0.005  # ... and the object's nearest part is pushed this far past where it must be
PRE_ENTRY = 0.12  # the object is lowered this far before its release point, outside (m)
INSERT_SPEED = 0.4
PUSH_TILT = np.deg2rad(50)
PUSH_HEIGHT = 0.5  # push the object's nearest part at this fraction of its height


def opening(scene: Scene, region: str, towards: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(entry direction (3,) horizontal unit, the opening plane's offset along it (m), half-extents
    (3,) of the region in world axes) for the region face that looks towards the point ``towards``."""
    box = scene.region_box(region)
    total = np.abs(box.rotation @ box.half)
    d = box.center - np.asarray(towards, dtype=np.float64)
    axis = int(np.argmax(np.abs(d[:2])))
    entry = np.zeros(3)
    entry[axis] = np.sign(d[axis])
    return entry, float(box.center @ entry - total[axis]), total


def front_plane(scene: Scene, parent: str, direction: np.ndarray, lateral: tuple[float, float]) -> float:
    """Nearest extent along ``direction`` of the parent object's own body geoms (not its doors or
    drawers) that overlap the lateral interval ``lateral`` (m, along ``direction`` turned +90°)."""
    model, data = scene.sim.model._model, scene.sim.data._data
    side = np.array([-direction[1], direction[0], 0.0])
    best = np.inf
    for g in collision_geoms(model, [scene.body_id(parent)]):
        c = geom_corners(model, data, [g])
        across = c @ side
        if across.max() > lateral[0] and across.min() < lateral[1]:
            best = min(best, float((c @ direction).min()))
    return best


def hand_front(scene: Scene, direction: np.ndarray) -> float:
    """The hand's (gripper bodies') farthest extent along ``direction`` (world, m)."""
    return float(hand_span(scene, direction)[1])


def hand_span(scene: Scene, direction: np.ndarray) -> np.ndarray:
    """(min, max) (2,) of the hand's (gripper bodies') extent along ``direction`` (world, m)."""
    model, data = scene.sim.model._model, scene.sim.data._data
    bodies = [b for b in range(model.nbody) if model.body(b).name.startswith("gripper0_")]
    proj = geom_corners(model, data, collision_geoms(model, bodies)) @ direction
    return np.array([proj.min(), proj.max()])


def insert_through_opening(
    motion: Motion,
    name: str,
    region: str,
    offset_xy: tuple[float, float] = (0.0, 0.0),
    must_clear: float = 0.0,
    exclude: tuple[str, ...] = (),
) -> Actions:
    """Carry the held ``name`` into ``region`` through its opening, release, push it further in.

    ``offset_xy``: world offset (m) of the object's origin from the region's centre (its component
    along the entry direction is ignored: the depth follows from the hand); ``must_clear``: how far past the opening plane the object's nearest part must end.
    """
    scene = motion.scene
    entry, plane, total = opening(scene, region, scene.pos(name))
    box = scene.region_box(region)
    bottom_below_origin = scene.pos(name)[2] - scene.box(name).bottom
    release_z = float(box.center[2] - total[2]) + RELEASE_CLEARANCE + bottom_below_origin  # origin z
    lateral_xy = box.center + np.array([offset_xy[0], offset_xy[1], 0.0])

    def eef_for_origin(along: float, z: float) -> np.ndarray:  # keep the current hold offset
        origin = lateral_xy - entry * float(lateral_xy @ entry) + entry * along
        origin[2] = z
        return origin + (scene.eef_pos() - scene.pos(name))

    # how deep the origin may go: the hand's front stops HAND_MARGIN before the parent's front
    hand_ahead = hand_front(scene, entry) - float(scene.pos(name) @ entry)
    parent = scene.site_parent(region)
    if parent is not None and parent in scene.objects():
        side = np.array([-entry[1], entry[0], 0.0])
        hand_side = hand_span(scene, side) - float(scene.pos(name) @ side) + float(lateral_xy @ side)
        plane = min(plane, front_plane(scene, parent, entry, hand_side))
    deepest = float(box.center @ entry + total @ np.abs(entry)) - 0.02
    along = min(plane - HAND_MARGIN - hand_ahead, deepest)
    obstacles = travel_height(scene, exclude=(name, *exclude))
    carry_z = max(
        scene.eef_pos()[2], obstacles + TRAVEL_CLEARANCE + scene.eef_pos()[2] - scene.box(name).bottom
    )
    motion.note("insert", f"along={along:.3f} plane={plane:.3f} hand_ahead={hand_ahead:.3f}")
    yield from motion.lift_to(carry_z)
    pre = eef_for_origin(along - PRE_ENTRY, release_z)
    yield from motion.move(np.array([pre[0], pre[1], carry_z]), tol=0.012, rot_tol=0.06, max_steps=200)
    yield from motion.move(lambda: eef_for_origin(along - PRE_ENTRY, release_z), tol=0.008, max_steps=80)
    yield from motion.move(
        lambda: eef_for_origin(along, release_z), tol=0.006, max_steps=100, speed=INSERT_SPEED, stall=6
    )
    yield from motion.open_gripper()
    yield from motion.move(scene.eef_pos() - entry * 0.05, tol=0.01, max_steps=30)

    def nearest_part() -> float:
        lo, hi = world_aabb(scene.sim, scene.body_id(name))
        return float(min(lo @ entry, hi @ entry))  # entry is an axis: the AABB face towards us

    target = plane + must_clear + INSIDE_MARGIN
    if nearest_part() < target:
        lo, hi = world_aabb(scene.sim, scene.body_id(name))
        contact = (lo + hi) / 2
        contact = contact - entry * float((contact @ entry) - nearest_part())
        contact[2] = lo[2] + PUSH_HEIGHT * (hi[2] - lo[2])
        yield from push_along(
            motion, contact, entry, lambda: nearest_part() >= target, tilt=PUSH_TILT, name="push_in"
        )
    motion.grip = CLOSE


def put_through_opening(
    name: str,
    region: str,
    grasp: Callable[[Scene, str], Grasp] = mug_handle_grasp,
    offset_xy: tuple[float, float] = (0.0, 0.0),
    must_clear: float = 0.0,
    exclude: tuple[str, ...] = (),
) -> Callable[[Motion], Actions]:
    """Skill: pick ``name`` with ``grasp`` and insert it into ``region`` through its opening."""

    def skill(motion: Motion) -> Actions:
        yield from pick(motion, name, grasp)
        motion.grip = CLOSE
        yield from insert_through_opening(motion, name, region, offset_xy, must_clear, exclude)

    return skill
