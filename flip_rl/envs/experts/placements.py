"""Where a held object should go: its body origin's target xy, the height of its bottom, its yaw.

LIBERO's predicates test the *body origin*: ``In(a, region)`` wants it inside the region's box (and
contact with the region's parent); ``On(a, b)`` wants it above ``b``'s origin within 3 cm in xy and in
contact; ``On(a, site)`` wants it within the site's xy half-sizes, 0–10 cm above the site's top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flip_rl.envs.experts.scene import Scene

RELEASE_CLEARANCE = 0.015  # object bottom this far above the support when released (m)


@dataclass
class Placement:
    """``origin_xy`` (2,) target of the object's body origin; ``bottom_z`` release height of its bottom
    (m); ``align_yaw``: if set, the world yaw (rad) the object's narrow horizontal axis should take."""

    origin_xy: np.ndarray
    bottom_z: float
    align_yaw: float | None = None
    min_eef_z: float = -np.inf  # keep the hand's palm above a container's rim


PALM_ABOVE_EEF = 0.023  # the palm (21 cm across the fingers) starts this far above robot0_eef_pos (m)
RIM_CLEARANCE = 0.01


def into_region(
    scene: Scene,
    region: str,
    offset_xy: np.ndarray | None = None,
    palm_above_rim: bool = True,
    held: str | None = None,
    spread: tuple[float, float] | None = None,
) -> Placement:
    """Into a container region (basket, caddy compartment, drawer, microwave): centred, low, aligned.

    With ``palm_above_rim`` the object is released no lower than where the palm clears the top of
    the region's parent object (the palm is wider than a basket), so it may drop the last cm.
    With ``spread`` (max |offset| in x, y, m) and ``held`` (the object being placed), the target is
    moved, within that range, as far as possible from objects already in the region (as they lie now).
    """
    box = scene.region_box(region)
    total = np.abs(box.rotation @ box.half)  # LIBERO's in_box uses |R·size| as world half-extents
    offset = np.zeros(2) if offset_xy is None else np.asarray(offset_xy, dtype=np.float64)
    if spread is not None:
        offset = _away_from_contents(scene, box.center, total, offset, held, np.asarray(spread))
    xy = box.center[:2] + offset
    align = None
    if min(total[:2]) < 0.7 * max(total[:2]):
        align = 0.0 if total[0] < total[1] else np.pi / 2
    parent = scene.site_parent(region)
    min_eef = -np.inf
    if palm_above_rim and parent is not None and parent in scene.objects():
        min_eef = scene.box(parent).top - PALM_ABOVE_EEF + RIM_CLEARANCE
    bottom = float(box.center[2] - total[2]) + RELEASE_CLEARANCE
    return Placement(origin_xy=xy, bottom_z=bottom, align_yaw=align, min_eef_z=min_eef)


def onto_object(scene: Scene, support: str) -> Placement:
    """Onto another object (a plate): origin above the support's origin, bottom just above its top."""
    origin = scene.pos(support)
    return Placement(origin_xy=origin[:2].copy(), bottom_z=scene.box(support).top + RELEASE_CLEARANCE)


def onto_site(scene: Scene, site: str, offset_xy: np.ndarray | None = None) -> Placement:
    """Onto a flat site region (a stove's cook region, a table zone): centred, just above its top."""
    box = scene.region_box(site)
    xy = box.center[:2] + (np.zeros(2) if offset_xy is None else offset_xy)
    top = float(box.center[2] + abs(box.half[2]))
    return Placement(origin_xy=xy, bottom_z=top + RELEASE_CLEARANCE)


def _away_from_contents(
    scene: Scene,
    centre: np.ndarray,
    total: np.ndarray,
    wanted: np.ndarray,
    held: str | None,
    spread: np.ndarray,
) -> np.ndarray:
    """The offset within ±``spread`` farthest (xy) from the origins of objects inside the region.

    A container whose body origin lies inside its own region (LIBERO's basket: origin on its floor)
    counts as content too, so the target also keeps off the region's centre.
    """
    contents = []
    for name in scene.objects():
        if name == held:
            continue
        p = scene.pos(name)
        if np.all(np.abs(p - centre) < total + np.array([0.0, 0.0, 0.01])):
            contents.append(p[:2] - centre[:2])
    if not contents:
        return wanted
    best, best_score = wanted, -np.inf
    for dx in np.linspace(-spread[0], spread[0], 9):
        for dy in np.linspace(-spread[1], spread[1], 5):
            cand = np.array([dx, dy])
            score = min(float(np.linalg.norm(cand - c)) for c in contents) - 0.2 * float(
                np.linalg.norm(cand - wanted)
            )
            if score > best_score:
                best, best_score = cand, score
    return best
