"""StateRenderer: upright frames, metric depth and geom ids that agree with MuJoCo ray casts."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from flip_rl.envs.libero_tasks import init_states
from flip_rl.errors import InputError

SIZE = 32  # as in conftest.py
VISUAL_GROUP = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)  # robosuite renders visual geoms only


@pytest.fixture(scope="module")
def state():
    return init_states("libero_10", 0)[0]


def _ray(renderer, view, row, col):
    cam = renderer.camera(view)
    k, e = cam["K"], cam["extrinsic"]
    d_cam = np.linalg.inv(k) @ np.array([col + 0.5, row + 0.5, 1.0])
    d_world = e[:3, :3] @ d_cam
    unit = d_world / np.linalg.norm(d_world)
    geom = np.array([-1], dtype=np.int32)
    m, d = renderer.sim.model._model, renderer.sim.data._data
    dist = mujoco.mj_ray(m, d, e[:3, 3], unit, VISUAL_GROUP, 1, -1, geom)
    return dist * (unit @ e[:3, 2]), int(geom[0])


def test_shapes_and_dtypes(renderer, state):
    out = renderer.render(state)
    assert set(out) == {"agentview", "robot0_eye_in_hand"}
    for frame in out.values():
        assert frame["rgb"].shape == (SIZE, SIZE, 3) and frame["rgb"].dtype == np.uint8
        assert frame["depth"].shape == (SIZE, SIZE) and frame["depth"].dtype == np.float32
        assert frame["segmentation"].shape == (SIZE, SIZE) and frame["segmentation"].dtype == np.int32
        assert frame["rgb"].std() > 5  # a real scene, not a blank buffer
    assert renderer.sim.model.vis.quality.offsamples == 0  # anti-aliasing off by default


@pytest.mark.parametrize("view", ["agentview", "robot0_eye_in_hand"])
def test_depth_and_segmentation_match_ray_casts(renderer, state, view):
    """Ray casts through pixel centres (u = col + 0.5, v = row + 0.5) hit the rendered geom at its depth.

    A row- or column-mirrored image, or a wrong K/extrinsic, fails this."""
    out = renderer.render(state)[view]
    rng = np.random.default_rng(0)
    checked = 0
    for row, col in rng.integers(1, SIZE - 1, size=(40, 2)):
        z, geom = _ray(renderer, view, row, col)
        if geom < 0:
            continue
        seg = out["segmentation"][row, col]
        if seg != geom:  # a geom edge inside the pixel: allow only a neighbouring-pixel disagreement
            assert geom in out["segmentation"][row - 1 : row + 2, col - 1 : col + 2]
            continue
        assert abs(out["depth"][row, col] - z) < 1e-3 * max(z, 1.0)
        checked += 1
    assert checked >= 20


def test_agentview_is_upright(renderer, state):
    renderer.set_state(state)
    e = renderer.camera("agentview")["extrinsic"]
    assert e[:3, 1] @ np.array([0.0, 0.0, 1.0]) < -0.5  # image "down" (+v) points down in the world
    # the robot stands behind the table: its base is drawn above (smaller rows than) the table top
    out = renderer.render(state)["agentview"]
    model = renderer.sim.model

    def rows_of(word):
        geoms = [g for g in range(model.ngeom) if word in model.body_id2name(model.geom_bodyid[g])]
        return np.nonzero(np.isin(out["segmentation"], geoms))[0]

    table, base = rows_of("table"), rows_of("robot0_link0")
    assert len(table) > 20 and len(base) > 2
    assert base.mean() < table.mean()


def test_intrinsics(renderer):
    k = renderer.camera("agentview")["K"]
    fovy = renderer.sim.model.cam_fovy[renderer.sim.model.camera_name2id("agentview")]
    assert k[0, 0] == pytest.approx(0.5 * SIZE / np.tan(np.deg2rad(fovy) / 2))
    assert k[0, 2] == SIZE / 2 and k[1, 2] == SIZE / 2


def test_eye_in_hand_extrinsic_follows_state(renderer, state):
    renderer.set_state(state)
    before = renderer.camera("robot0_eye_in_hand")["extrinsic"]
    agent_before = renderer.camera("agentview")["extrinsic"]
    moved = state.copy()
    qadr = renderer.sim.model.get_joint_qpos_addr("robot0_joint1")
    moved[1 + qadr] += 0.3
    renderer.set_state(moved)
    after = renderer.camera("robot0_eye_in_hand")["extrinsic"]
    assert np.abs(after - before).max() > 1e-2
    np.testing.assert_allclose(renderer.camera("agentview")["extrinsic"], agent_before)


def test_render_is_deterministic(renderer, state):
    a = renderer.render_rgb(np.stack([state, state]))
    assert a.shape == (2, 2, SIZE, SIZE, 3)
    np.testing.assert_array_equal(a[0], a[1])


def test_bad_inputs(renderer):
    with pytest.raises(InputError, match="expected 123"):
        renderer.render(np.zeros(5))
    with pytest.raises(InputError, match="unknown camera"):
        renderer.camera("nope")
