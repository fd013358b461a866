"""Object geometry from MuJoCo collision geoms: oriented boxes for grasping and placing.

Objects are graspable where their *collision* geoms are, not at their body origin. ``object_box``
bounds every collision geom of a body's subtree (each geom's local AABB ``model.geom_aabb``) in the
body's own frame, which gives a tight oriented box for the boxes, cans and books of LIBERO.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Box:
    """An oriented box: ``center`` (3,) world m, ``rotation`` (3, 3) box-to-world, ``half`` (3,) m."""

    center: np.ndarray
    rotation: np.ndarray
    half: np.ndarray

    def corners(self) -> np.ndarray:
        """The 8 corners in world coordinates, (8, 3)."""
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return self.center + (signs * self.half) @ self.rotation.T

    @property
    def top(self) -> float:
        """Highest world z of the box (m)."""
        return float(self.corners()[:, 2].max())

    @property
    def bottom(self) -> float:
        """Lowest world z of the box (m)."""
        return float(self.corners()[:, 2].min())

    def vertical_axis(self) -> int:
        """Index of the box axis closest to world z."""
        return int(np.argmax(np.abs(self.rotation[2, :])))

    def horizontal_axes(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """((yaw, half-extent) of the narrow, then the wide horizontal box axis), yaw in radians.

        The horizontal half-extent of an axis is its half-length projected on the xy plane.
        """
        up = self.vertical_axis()
        out = []
        for i in range(3):
            if i == up:
                continue
            axis = self.rotation[:, i]
            extent = float(self.half[i] * np.linalg.norm(axis[:2]))
            out.append((float(np.arctan2(axis[1], axis[0])), extent))
        out.sort(key=lambda item: item[1])
        return out[0], out[1]


def body_subtree(model, body_id: int) -> list[int]:
    """Ids of ``body_id`` and all its descendants."""
    ids = [body_id]
    for b in range(body_id + 1, model.nbody):
        if model.body_parentid[b] in ids:
            ids.append(b)
    return ids


def collision_geoms(model, body_ids: list[int]) -> list[int]:
    """Geom ids on ``body_ids`` that take part in collisions (contype or conaffinity set)."""
    bodies = set(body_ids)
    return [
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]


def geom_corners(model, data, geom_ids: list[int]) -> np.ndarray:
    """World corners (8·n, 3) of the local AABBs of ``geom_ids``."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    out = []
    for g in geom_ids:
        aabb = np.asarray(model.geom_aabb[g], dtype=np.float64)
        local = aabb[:3] + signs * aabb[3:]
        rot = np.asarray(data.geom_xmat[g], dtype=np.float64).reshape(3, 3)
        out.append(np.asarray(data.geom_xpos[g]) + local @ rot.T)
    if not out:
        return np.zeros((0, 3))
    return np.concatenate(out)


def object_box(sim, body_id: int) -> Box:
    """Oriented bounding box of the collision geoms of ``body_id``'s subtree, in the body's frame."""
    model, data = sim.model._model, sim.data._data
    geoms = collision_geoms(model, body_subtree(model, body_id))
    if not geoms:
        raise ValueError(f"body {model.body(body_id).name!r} has no collision geoms")
    corners = geom_corners(model, data, geoms)
    rot = np.asarray(data.xmat[body_id], dtype=np.float64).reshape(3, 3)
    origin = np.asarray(data.xpos[body_id], dtype=np.float64)
    local = (corners - origin) @ rot
    lo, hi = local.min(axis=0), local.max(axis=0)
    return Box(center=origin + rot @ ((lo + hi) / 2), rotation=rot, half=(hi - lo) / 2)


def world_aabb(sim, body_id: int) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounds (lo (3,), hi (3,)) of ``body_id``'s subtree collision geoms."""
    model, data = sim.model._model, sim.data._data
    corners = geom_corners(model, data, collision_geoms(model, body_subtree(model, body_id)))
    return corners.min(axis=0), corners.max(axis=0)
