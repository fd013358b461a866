"""The exact simulator tracker: grid points lifted to 3-D, attached to the body they lie on, moved with it.

For every frame t of an episode (replaying its saved MuJoCo states):
1. render depth and geom segmentation of each view once (anti-aliasing off: exact depth, docs/design.md),
2. lift each grid point (u, v) along its camera ray to the rendered depth of its pixel → world point,
3. express it in the frame of the body its geom belongs to (``model.geom_bodyid``; background → world),
4. for i = 0..L-1 move it with that body's pose at frame min(t+i, T-1) and project it with that frame's
   camera (the eye-in-hand camera moves), and
5. mark it invisible where it leaves the image, falls behind the camera, or lies deeper than that frame's
   depth render (occluded) by more than a tolerance.
Every frame's render is made once and serves as the lifting source of the tracks starting there and as
the occlusion test of the tracks started at t-1 .. t-L+1 passing through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from flip_rl.annotate.grid import query_grid
from flip_rl.annotate.tracks import check_frames, check_horizon, future_index, tracks_td
from flip_rl.errors import InputError


@dataclass
class SceneRecord:
    """What one replay of an episode leaves behind, per frame and view (all float64 unless noted).

    depth T×V×H×W float32 (metres), body T×V×H×W int32 (body id per pixel, 0 = world/background),
    K T×V×3×3, cam_to_world T×V×4×4, body_pos T×B×3, body_rot T×B×3×3, rgb T×V×H×W×3 uint8 (or None).
    """

    depth: np.ndarray
    body: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    body_pos: np.ndarray
    body_rot: np.ndarray
    rgb: np.ndarray | None = None


def record_scene(renderer: Any, states: np.ndarray, *, progress: bool = False) -> SceneRecord:
    """Replay ``states`` (T×S) in a :class:`~flip_rl.envs.replay.StateRenderer` built with depth and
    segmentation, rendering each frame once; returns the per-frame depth, body ids, cameras and body poses."""
    if not (getattr(renderer, "depth", False) and getattr(renderer, "segmentation", False)):
        raise InputError("the sim tracker needs a StateRenderer built with depth=True, segmentation=True")
    if getattr(renderer, "antialias", False):
        raise InputError("the sim tracker needs antialias=False (anti-aliased depth is off by up to 35 cm)")
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2:
        raise InputError(f"states must be T×S, got shape {states.shape}")
    views: Sequence[str] = renderer.views
    t_len, v_len, size = states.shape[0], len(views), renderer.image_size
    model = renderer.sim.model
    geom_body = np.asarray(model.geom_bodyid, dtype=np.int32)
    n_body = int(model.nbody)
    rec = SceneRecord(
        depth=np.empty((t_len, v_len, size, size), np.float32),
        body=np.empty((t_len, v_len, size, size), np.int32),
        K=np.empty((t_len, v_len, 3, 3)),
        cam_to_world=np.empty((t_len, v_len, 4, 4)),
        body_pos=np.empty((t_len, n_body, 3)),
        body_rot=np.empty((t_len, n_body, 3, 3)),
        rgb=np.empty((t_len, v_len, size, size, 3), np.uint8),
    )
    for t in tqdm(range(t_len), desc="render", leave=False, disable=not progress):
        out = renderer.render(states[t])
        data = renderer.sim.data
        rec.body_pos[t] = np.asarray(data.xpos).reshape(n_body, 3)
        rec.body_rot[t] = np.asarray(data.xmat).reshape(n_body, 3, 3)
        for v, view in enumerate(views):
            seg = out[view]["segmentation"]
            rec.body[t, v] = np.where(seg >= 0, geom_body[np.clip(seg, 0, None)], 0)
            rec.depth[t, v] = out[view]["depth"]
            rec.rgb[t, v] = out[view]["rgb"]
            cam = renderer.camera(view)
            rec.K[t, v] = cam["K"]
            rec.cam_to_world[t, v] = cam["extrinsic"]
    return rec


def track_scene(
    rec: SceneRecord,
    grid_uv: np.ndarray,
    horizon: int,
    *,
    depth_tolerance: float = 0.01,
    depth_tolerance_rel: float = 0.02,
    chunk: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """Tracks of ``grid_uv`` (K×2) from every frame of a :class:`SceneRecord` → points T×V×L×K×2, visible T×V×L×K.

    A point is occluded at a step when its camera depth exceeds the rendered depth of the pixel it projects
    to by more than ``depth_tolerance + depth_tolerance_rel · depth`` (metres).
    """
    t_len, v_len, height, width = rec.depth.shape
    k = grid_uv.shape[0]
    grid_uv = np.asarray(grid_uv, dtype=np.float64)
    col0 = np.clip(np.floor(grid_uv[:, 0]).astype(np.int64), 0, width - 1)
    row0 = np.clip(np.floor(grid_uv[:, 1]).astype(np.int64), 0, height - 1)
    fut = future_index(t_len, horizon)  # T×L
    points = np.empty((t_len, v_len, horizon, k, 2), np.float32)
    visible = np.empty((t_len, v_len, horizon, k), bool)
    world_to_cam = np.linalg.inv(rec.cam_to_world)  # T×V×4×4
    for v in range(v_len):
        for a in range(0, t_len, chunk):
            ts = np.arange(a, min(a + chunk, t_len))
            z0 = rec.depth[ts, v][:, row0, col0].astype(np.float64)  # n×K
            body = rec.body[ts, v][:, row0, col0]  # n×K
            kin = rec.K[ts, v]  # n×3×3
            fx, fy = kin[:, 0, 0][:, None], kin[:, 1, 1][:, None]
            cx, cy = kin[:, 0, 2][:, None], kin[:, 1, 2][:, None]
            cam_pts = np.stack(
                [(grid_uv[None, :, 0] - cx) / fx * z0, (grid_uv[None, :, 1] - cy) / fy * z0, z0], -1
            )  # n×K×3
            c2w = rec.cam_to_world[ts, v]  # n×4×4
            world = np.einsum("nij,nkj->nki", c2w[:, :3, :3], cam_pts) + c2w[:, None, :3, 3]
            tb = ts[:, None].repeat(k, 1)
            pos0, rot0 = rec.body_pos[tb, body], rec.body_rot[tb, body]  # n×K×3, n×K×3×3
            local = np.einsum("nkji,nkj->nki", rot0, world - pos0)  # R^T (x - p)
            f = fut[ts]  # n×L
            fb = f[:, :, None].repeat(k, 2)  # n×L×K
            bb = body[:, None, :].repeat(horizon, 1)
            pos, rot = rec.body_pos[fb, bb], rec.body_rot[fb, bb]  # n×L×K×3(×3)
            moved = np.einsum("nlkij,nkj->nlki", rot, local) + pos
            w2c = world_to_cam[f, v]  # n×L×4×4
            cam = np.einsum("nlij,nlkj->nlki", w2c[..., :3, :3], moved) + w2c[..., None, :3, 3]
            kf = rec.K[f, v]  # n×L×3×3
            z = cam[..., 2]
            zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
            u = kf[..., 0, 0, None] * cam[..., 0] / zs + kf[..., 0, 2, None]
            vv = kf[..., 1, 1, None] * cam[..., 1] / zs + kf[..., 1, 2, None]
            inside = (z > 0) & (u >= 0) & (u < width) & (vv >= 0) & (vv < height)
            col = np.clip(np.floor(u).astype(np.int64), 0, width - 1)
            row = np.clip(np.floor(vv).astype(np.int64), 0, height - 1)
            seen = rec.depth[fb, v, row, col].astype(np.float64)
            unoccluded = z <= seen + depth_tolerance + depth_tolerance_rel * seen
            pts = np.stack([u, vv], -1)
            pts[:, 0] = grid_uv[None]  # step 0 is the grid itself (exact, not re-projected)
            vis = inside & unoccluded
            vis[:, 0] = True
            points[ts, v] = pts.astype(np.float32)
            visible[ts, v] = vis
    return points, visible


class SimTracker:
    """Exact tracks from replayed MuJoCo states (see module docstring); needs ``states``.

    ``renderer`` is a :class:`~flip_rl.envs.replay.StateRenderer` with ``depth=True, segmentation=True,
    antialias=False`` whose views and image size match the frames.
    """

    name = "sim"
    needs_states = True

    def __init__(
        self,
        renderer: Any,
        *,
        depth_tolerance: float = 0.01,
        depth_tolerance_rel: float = 0.02,
        progress: bool = False,
    ) -> None:
        self.renderer = renderer
        self.depth_tolerance = float(depth_tolerance)
        self.depth_tolerance_rel = float(depth_tolerance_rel)
        self.progress = progress
        self.last_record: SceneRecord | None = None

    def track(
        self,
        frames: torch.Tensor | np.ndarray | None,
        *,
        grid: int,
        horizon: int,
        states: np.ndarray | None = None,
    ) -> TensorDict:
        """Tracks of every frame; ``frames`` (T×V×3×H×W) only fixes the expected shape and may be None.

        The rendered RGB of the replay is kept in ``self.last_record.rgb`` (T×V×H×W×3) for callers that
        re-render the pixels at the tracker's size.
        """
        check_horizon(horizon, grid)
        if states is None:
            raise InputError("the sim tracker needs the episode's simulator states (HDF5 `states`)")
        states = np.asarray(states)
        size, views = self.renderer.image_size, len(self.renderer.views)
        if frames is not None:
            f = check_frames(frames)
            if f.shape[0] != states.shape[0]:
                raise InputError(f"frames has {f.shape[0]} steps but states has {states.shape[0]}")
            if tuple(f.shape[1:]) != (views, 3, size, size):
                raise InputError(
                    f"frames are {tuple(f.shape[1:])} per step but the renderer gives "
                    f"{(views, 3, size, size)} (views {list(self.renderer.views)}, {size} px)"
                )
        rec = record_scene(self.renderer, states, progress=self.progress)
        self.last_record = rec
        grid_uv = query_grid(grid, size, size).numpy()
        points, visible = track_scene(
            rec,
            grid_uv,
            horizon,
            depth_tolerance=self.depth_tolerance,
            depth_tolerance_rel=self.depth_tolerance_rel,
        )
        return tracks_td(points, visible)
