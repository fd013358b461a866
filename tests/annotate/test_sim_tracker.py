"""The exact simulator tracker on a real LIBERO scene: known rigid motions, static points, occlusion."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flip_rl.annotate.grid import query_grid
from flip_rl.annotate.sim_tracker import SimTracker
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE
from flip_rl.errors import InputError

SIZE, GRID = 64, 16

replay = pytest.importorskip("flip_rl.envs.replay")


@pytest.fixture(scope="module")
def scene():
    from flip_rl.envs.libero_tasks import init_states

    r = replay.StateRenderer("libero_10", 0, image_size=SIZE, depth=True, segmentation=True)
    s0 = init_states("libero_10", 0)[0]
    r.set_state(s0)
    yield r, np.asarray(r.sim.get_state().flatten())
    r.close()


def _free_joints(sim):
    """(body id, qpos address) of every free joint."""
    m = sim.model
    return [(int(m.jnt_bodyid[j]), int(m.jnt_qposadr[j])) for j in range(m.njnt) if int(m.jnt_type[j]) == 0]


def _lift(r, view, state, uv):
    """World points of pixel coordinates uv (K×2) at a state, from its depth render and camera."""
    out = r.render(state)[view]
    cam = r.camera(view)
    k, e = cam["K"], cam["extrinsic"]
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    z = out["depth"][row, col].astype(np.float64)
    xc = np.stack([(uv[:, 0] - k[0, 2]) / k[0, 0] * z, (uv[:, 1] - k[1, 2]) / k[1, 1] * z, z], -1)
    bodies = r.sim.model.geom_bodyid[out["segmentation"][row, col]]
    bodies = np.where(out["segmentation"][row, col] >= 0, bodies, 0)
    return xc @ e[:3, :3].T + e[:3, 3], bodies, out


def _project(r, view, state, x):
    """Pixel coordinates (K×2) and camera depth (K) of world points at a state."""
    r.set_state(state)
    cam = r.camera(view)
    w2c = np.linalg.inv(cam["extrinsic"])
    xc = x @ w2c[:3, :3].T + w2c[:3, 3]
    k = cam["K"]
    return np.stack(
        [k[0, 0] * xc[:, 0] / xc[:, 2] + k[0, 2], k[1, 1] * xc[:, 1] / xc[:, 2] + k[1, 2]], -1
    ), xc[:, 2]


def _most_visible_object(r, state, bodies):
    free = {b: adr for b, adr in _free_joints(r.sim)}
    counts = {b: int((bodies == b).sum()) for b in free}
    body = max(counts, key=counts.get)
    assert counts[body] >= 3, "no free object covers grid points in agentview; test scene changed"
    return body, free[body]


def test_rigid_translation_and_rotation_recovered(scene) -> None:
    r, s0 = scene
    grid = query_grid(GRID, SIZE).numpy()
    x0, bodies, _ = _lift(r, "agentview", s0, grid)
    body, adr = _most_visible_object(r, s0, bodies)
    on = bodies == body
    # translate by a known displacement and rotate about the world z axis by a known angle
    d = np.array([0.08, -0.06, 0.03])
    angle = np.deg2rad(25.0)
    rz = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    s1 = s0.copy()
    qpos = s1[1 : 1 + r.sim.model.nq]
    centre0 = qpos[adr : adr + 3].copy()
    qpos[adr : adr + 3] = centre0 + d
    w, x, y, z = qpos[adr + 3 : adr + 7]
    qz = np.array([np.cos(angle / 2), 0, 0, np.sin(angle / 2)])  # world-frame rotation: q' = qz * q
    qpos[adr + 3 : adr + 7] = [
        qz[0] * w - qz[3] * z,
        qz[0] * x - qz[3] * y,
        qz[0] * y + qz[3] * x,
        qz[0] * z + qz[3] * w,
    ]
    s1[1 : 1 + r.sim.model.nq] = qpos
    tracks = SimTracker(r).track(None, grid=GRID, horizon=2, states=np.stack([s0, s1]))
    pts, vis = tracks[FLOW_POINTS].numpy(), tracks[FLOW_VISIBLE].numpy()
    assert pts.shape == (2, 2, 2, GRID * GRID, 2) and vis.shape == (2, 2, 2, GRID * GRID)
    assert np.allclose(pts[:, :, 0], grid[None, None])
    # the body origin is the rotation centre
    x1 = (x0[on] - centre0) @ rz.T + centre0 + d
    expected, _ = _project(r, "agentview", s1, x1)
    err = np.linalg.norm(pts[0, 0, 1, on] - expected, axis=-1)
    assert err.max() < 0.5, f"rigid motion error {err.max():.3f} px"
    moved = np.linalg.norm(pts[0, 0, 1, on] - grid[on], axis=-1)
    assert moved.min() > 1.0, "the object barely moved; the test would not see a wrong tracker"
    # static scenery stays put
    static = bodies == 0
    assert static.sum() > 20
    assert np.abs(pts[0, 0, 1, static] - grid[static]).max() < 0.1
    # tracks past the end hold still
    assert np.allclose(pts[1, :, 1], pts[1, :, 0])


def test_moving_eye_in_hand_camera_stays_on_the_surface(scene) -> None:
    r, s0 = scene
    grid = query_grid(GRID, SIZE).numpy()
    s1 = s0.copy()
    s1[1:8] += np.array([0.15, -0.1, 0.1, 0.1, 0.0, 0.1, 0.2])  # the seven arm joints
    tracks = SimTracker(r).track(None, grid=GRID, horizon=2, states=np.stack([s0, s1]))
    pts, vis = tracks[FLOW_POINTS].numpy()[0, 1, 1], tracks[FLOW_VISIBLE].numpy()[0, 1, 1]
    assert np.linalg.norm(pts - grid, axis=-1).mean() > 2.0, "the wrist camera did not move"
    x0, bodies, _ = _lift(r, "robot0_eye_in_hand", s0, grid)
    _, z_pred = _project(r, "robot0_eye_in_hand", s1, x0)
    depth1 = r.render(s1)["robot0_eye_in_hand"]["depth"]
    col, row = np.floor(pts[vis, 0]).astype(int), np.floor(pts[vis, 1]).astype(int)
    gap = np.abs(depth1[row, col] - z_pred[vis])
    assert vis.sum() > 20 and np.median(gap) < 0.005, f"median depth gap {np.median(gap):.4f} m"


def test_occluded_points_are_flagged(scene) -> None:
    r, s0 = scene
    grid = query_grid(GRID, SIZE).numpy()
    x0, bodies, _ = _lift(r, "agentview", s0, grid)
    body, adr = _most_visible_object(r, s0, bodies)
    static = np.flatnonzero(bodies == 0)
    r.set_state(s0)
    cam_pos = r.camera("agentview")["extrinsic"][:3, 3]
    # put the object on the camera ray of a static point, between it and the camera
    target = static[np.argmin(np.abs(grid[static] - SIZE / 2).sum(-1))]
    s1 = s0.copy()
    s1[1 + adr : 1 + adr + 3] = cam_pos + 0.7 * (x0[target] - cam_pos)
    seg = r.render(s1)["agentview"]["segmentation"]
    row, col = int(grid[target, 1]), int(grid[target, 0])
    assert r.sim.model.geom_bodyid[seg[row, col]] == body, "setup: the object does not cover the point"
    tracks = SimTracker(r).track(None, grid=GRID, horizon=2, states=np.stack([s0, s1]))
    vis = tracks[FLOW_VISIBLE].numpy()[0, 0, 1]
    assert not vis[target]
    hidden = np.asarray(
        r.sim.model.geom_bodyid[seg[grid[static, 1].astype(int), grid[static, 0].astype(int)]]
    )
    uncovered = static[
        (hidden != body) & (seg[grid[static, 1].astype(int), grid[static, 0].astype(int)] >= 0)
    ]
    assert vis[uncovered].mean() > 0.95  # static points the object does not cover stay visible


def test_sim_tracker_rejects_bad_input(scene) -> None:
    r, s0 = scene
    with pytest.raises(InputError, match="states"):
        SimTracker(r).track(None, grid=4, horizon=2, states=None)
    frames = torch.zeros(2, 1, 3, SIZE, SIZE, dtype=torch.uint8)
    with pytest.raises(InputError, match="renderer"):
        SimTracker(r).track(frames, grid=4, horizon=2, states=np.stack([s0, s0]))
