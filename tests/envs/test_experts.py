"""Scripted experts: factory errors, controller convergence, geometry, and LIBERO episodes."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from flip_rl.envs.experts import make_expert
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.experts.clearance import footprint_clearance
from flip_rl.envs.experts.controller import (
    EndEffectorController,
    gripper_down_rotation,
    nearest_symmetric_yaw,
    rotation_error,
)
from flip_rl.envs.experts.geometry import Box, object_box
from flip_rl.errors import InputError


def test_make_expert_rejects_unknown_suites_and_tasks():
    with pytest.raises(InputError, match="libero_goal"):
        make_expert("libero_goal", 0)
    for bad in (-1, 10, 2.0, True):
        with pytest.raises(InputError, match="task_id"):
            make_expert("libero_10", bad)


def test_make_expert_gives_an_expert_for_every_libero_10_task():
    for task_id in range(10):
        expert = make_expert("libero_10", task_id)
        assert isinstance(expert, ScriptedExpert)
        assert not expert.finished
        with pytest.raises(RuntimeError, match="reset"):
            expert.act({})


def _rot_exp(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector ``v`` (Rodrigues)."""
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _simulate(controller, target, target_rot, steps=150, sag=0.0007):
    """A lagging point-mass arm: 12 mm/step per unit action, plus a constant downward sag (m/step)."""
    pos, rot, vel = np.zeros(3), gripper_down_rotation(0.3), np.zeros(3)
    for _ in range(steps):
        a = controller(pos, rot, target, target_rot)
        assert a.shape == (6,) and np.all(np.abs(a) <= 1.0 + 1e-9)
        vel = 0.5 * vel + 0.5 * 0.012 * a[:3]
        pos = pos + vel - np.array([0.0, 0.0, sag])
        rot = _rot_exp(0.065 * a[3:]) @ rot
    return pos, rot


def test_controller_reaches_a_waypoint_and_its_integral_removes_the_sag():
    target, target_rot = np.array([0.10, -0.05, 0.08]), gripper_down_rotation(1.2)
    pos, rot = _simulate(EndEffectorController(), target, target_rot)
    assert np.linalg.norm(pos - target) < 1e-3
    assert np.linalg.norm(rotation_error(target_rot, rot)) < 1e-2
    # pure P control stops short against the same sag: the integral term is what closes the gap
    from flip_rl.envs.experts.params import ControllerGains

    p_only = EndEffectorController(ControllerGains(ki_pos=0.0))
    pos_p, _ = _simulate(p_only, target, target_rot)
    assert np.linalg.norm(pos_p - target) > 2 * np.linalg.norm(pos - target)


def test_controller_scales_large_errors_onto_the_straight_line():
    a = EndEffectorController()(np.zeros(3), np.eye(3), np.array([1.0, 0.5, 0.0]), None)
    assert np.max(np.abs(a[:3])) == pytest.approx(1.0)  # saturated by scaling, not per-axis clipping
    direction = np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0])
    assert a[:3] @ direction / np.linalg.norm(a[:3]) > 0.999
    np.testing.assert_array_equal(a[3:], 0.0)


def test_rotation_helpers():
    r = gripper_down_rotation(0.7)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-12)  # pointing down
    np.testing.assert_allclose(r[:2, 0], [np.cos(0.7), np.sin(0.7)], atol=1e-12)  # fingers close along x
    err = rotation_error(gripper_down_rotation(0.9), r)
    np.testing.assert_allclose(err, [0, 0, 0.2], atol=1e-9)  # a pure yaw about world z
    np.testing.assert_allclose(np.linalg.norm(rotation_error(np.diag([1.0, -1.0, -1.0]), np.eye(3))), np.pi)
    for yaw in np.linspace(-4, 4, 17):
        y = nearest_symmetric_yaw(yaw)
        assert abs(y - np.pi / 2) <= np.pi / 2 + 1e-9
        assert abs(np.sin(y - yaw)) < 1e-9  # same up to a half turn


def test_reachable_yaw_takes_the_smaller_turn_while_the_wrist_allows_it():
    from flip_rl.envs.experts.controller import HOME_YAW, YAW_MARGIN, reachable_yaw, yaw_gap

    assert yaw_gap(0.1, np.pi - 0.05) == pytest.approx(0.15) and yaw_gap(1.0, 1.0 + np.pi) == pytest.approx(
        0.0
    )

    assert reachable_yaw(np.pi - 0.05, near=0.1) == pytest.approx(-0.05)  # not a 3-rad turn of the hand
    assert reachable_yaw(-0.05, near=3.0) == pytest.approx(np.pi - 0.05)
    assert reachable_yaw(1.0, near=1.2) == pytest.approx(1.0)
    far = reachable_yaw(-0.3 - YAW_MARGIN, near=-0.2)  # past the margin: the equivalent within ±90° of home
    assert abs(far - HOME_YAW) <= np.pi / 2 and abs(np.sin(far + 0.3 + YAW_MARGIN)) < 1e-9
    for yaw in np.linspace(-4, 4, 17):
        for near in np.linspace(-0.5, np.pi + 0.5, 9):
            y = reachable_yaw(yaw, near)
            assert abs(y - HOME_YAW) <= np.pi / 2 + YAW_MARGIN + 1e-9 and abs(np.sin(y - yaw)) < 1e-9


def test_box_axes_and_extents():
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw 90°
    box = Box(center=np.array([0.1, 0.2, 0.5]), rotation=rot, half=np.array([0.05, 0.02, 0.01]))
    assert box.top == pytest.approx(0.51) and box.bottom == pytest.approx(0.49)
    (narrow_yaw, narrow), (wide_yaw, wide) = box.horizontal_axes()
    assert narrow == pytest.approx(0.02) and wide == pytest.approx(0.05)
    assert abs(np.sin(narrow_yaw - np.pi)) < 1e-9 and abs(np.sin(wide_yaw - np.pi / 2)) < 1e-9


def test_object_box_bounds_collision_geoms_only():
    xml = """<mujoco><worldbody>
      <body name="obj" pos="0.1 0 0.3" euler="0 0 90">
        <freejoint/>
        <geom type="box" size="0.04 0.01 0.02" pos="0.01 0 0"/>
        <geom type="sphere" size="0.01" pos="0 0 0.03"/>
        <geom type="box" size="0.5 0.5 0.5" contype="0" conaffinity="0" group="1"/>
      </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    sim = SimpleNamespace(model=SimpleNamespace(_model=model), data=SimpleNamespace(_data=data))
    box = object_box(sim, model.body("obj").id)
    np.testing.assert_allclose(box.half, [0.04, 0.01, 0.03], atol=1e-9)  # the big visual box is ignored
    np.testing.assert_allclose(box.center, [0.1, 0.01, 0.31], atol=1e-9)  # rotated 90° about z
    assert box.horizontal_axes()[0][1] == pytest.approx(0.01)


def test_footprint_clearance_gap_and_overlap():
    axes = np.eye(2)
    half = np.array([0.01, 0.01])
    boxes = [(np.array([0.05, -0.01]), np.array([0.07, 0.01]))]
    assert footprint_clearance(np.zeros(2), axes, half, boxes) == pytest.approx(0.04)
    assert footprint_clearance(np.array([0.055, 0.0]), axes, half, boxes) < 0
    assert footprint_clearance(np.zeros(2), axes, half, []) == np.inf


def test_task_0_expert_succeeds_from_a_fixed_init_state(expert_episodes):
    (result,) = expert_episodes(0, [0], max_steps=700)
    assert result.success and result.held_success
    assert 0 < result.length <= result.total_steps <= 700


def test_seeded_reset_fixes_the_caddy_and_task_5_places_the_book_from_init_state_15():
    """LIBERO's init states do not hold task 5's jointless caddy: the reset seed places it. Init state 15
    failed in every unseeded run before the book was aimed by its box centre and carried over the caddy."""
    from flip_rl.envs.experts.rollout import (
        libero_init_states,
        make_state_env,
        reset_to_init_state,
        run_expert_episode,
    )

    env = make_state_env("libero_10", 5)
    states = libero_init_states("libero_10", 5)
    try:
        caddy = env.env.sim.model.body_name2id("desk_caddy_1_main")

        def caddy_xy(seed):
            reset_to_init_state(env, states[15], settle_steps=0, seed=seed)
            return env.env.sim.data.body_xpos[caddy][:2].copy()

        assert np.array_equal(caddy_xy(15), caddy_xy(15))
        assert not np.array_equal(caddy_xy(15), caddy_xy(16))
        result = run_expert_episode(env, make_expert("libero_10", 5), states[15], max_steps=400, seed=15)
    finally:
        env.close()
    assert result.success


@pytest.mark.slow
@pytest.mark.parametrize("task_id", [0, 1, 5, 7])
def test_required_task_experts_over_several_init_states(task_id, expert_episodes):
    results = expert_episodes(task_id, [1, 2, 3, 4], max_steps=700)
    assert sum(r.success for r in results) >= 3


class _FakeScene:
    """A basket region with one object already inside and one held above it (no simulator)."""

    def __init__(self, inside_xy):
        self._pos = {
            "can_in": np.array([*inside_xy, 0.48]),
            "can_held": np.array([0.0, 0.0, 0.70]),
            "basket": np.array([0.0, 0.0, 0.40]),
        }

    def region_box(self, name):
        return Box(center=np.array([0.0, 0.0, 0.50]), rotation=np.eye(3), half=np.array([0.06, 0.06, 0.07]))

    def site_parent(self, name):
        return "basket"

    def objects(self):
        return list(self._pos)

    def pos(self, name):
        return self._pos[name]

    def box(self, name):
        return Box(
            center=self._pos[name] + [0, 0, 0.07], rotation=np.eye(3), half=np.array([0.08, 0.08, 0.07])
        )


def test_second_object_goes_away_from_the_first_as_it_lies():
    from flip_rl.envs.experts.placements import into_region

    scene = _FakeScene(inside_xy=(-0.01, 0.0))  # the first object rolled towards the centre
    spread = (0.032, 0.018)
    p = into_region(scene, "region", np.array([-0.03, 0.0]), held="can_held", spread=spread)
    assert p.origin_xy[0] == pytest.approx(0.032)  # the far side, not the requested -x side
    assert abs(p.origin_xy[1]) <= 0.018 + 1e-9
    assert p.min_eef_z > p.bottom_z  # released with the palm above the basket's rim
    alone = into_region(scene, "region", np.array([-0.03, 0.0]))  # no spread: exactly as requested
    np.testing.assert_allclose(alone.origin_xy, [-0.03, 0.0])
