"""Articulation skills of the scripted experts (drawer push, knob turn, door close, side entry):
geometry read from small MuJoCo models, and LIBERO-10 episodes of tasks 2, 3 and 9 (slow)."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from flip_rl.envs.experts.door import door_state
from flip_rl.envs.experts.geometry import Box
from flip_rl.envs.experts.knob import knob_state
from flip_rl.envs.experts.push import axis_rotation
from flip_rl.envs.experts.side_entry import opening


def _motion(xml: str) -> SimpleNamespace:
    """A stand-in for ``Motion`` whose scene's sim wraps a bare MuJoCo model (as robosuite's does)."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    sim = SimpleNamespace(model=SimpleNamespace(_model=model), data=SimpleNamespace(_data=data))
    return SimpleNamespace(scene=SimpleNamespace(sim=sim), model=model, data=data)


def test_axis_rotation_tilts_the_fingers_towards_the_push():
    push = np.array([0.0, 1.0, 0.0])
    tilt = np.deg2rad(50)
    rot = axis_rotation(np.cross(push, [0.0, 0.0, 1.0]), tilt)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    fingers = rot @ np.array([0.0, 0.0, -1.0])  # the fingers point down before the tilt
    np.testing.assert_allclose(fingers, [0.0, np.sin(tilt), -np.cos(tilt)], atol=1e-12)


KNOB = """<mujoco><worldbody>
  <body name="knob" pos="0.2 -0.1 0.9" euler="0 0 30">
    <joint name="knob_joint" type="hinge" axis="0 0 1" range="-0.005 2.1"/>
    <geom type="cylinder" size="0.045 0.0065" pos="0 0 0.0065"/>
    <geom type="box" size="0.045 0.012 0.018" pos="0 0 0.031"/>
  </body></worldbody></mujoco>"""


def test_knob_state_finds_the_hinge_the_ridge_and_the_disk_top():
    m = _motion(KNOB)
    m.data.qpos[0] = 0.4
    mujoco.mj_forward(m.model, m.data)
    q, anchor, ridge_yaw, disk_top, ridge_top = knob_state(m, "knob_joint")
    assert q == pytest.approx(0.4)
    np.testing.assert_allclose(anchor, [0.2, -0.1, 0.9], atol=1e-9)
    # the ridge is long along the knob's x axis, so its narrow side is its y axis, turned with the knob
    narrow = np.deg2rad(30) + 0.4 + np.pi / 2
    assert abs(np.sin(ridge_yaw - narrow)) < 1e-6
    # the disk's top: its AABB corners rotate with the knob but stay at the same height
    assert disk_top == pytest.approx(0.9 + 0.013, abs=1e-6)
    assert ridge_top == pytest.approx(0.9 + 0.049, abs=1e-6)


DOOR = """<mujoco><worldbody>
  <body name="frame" pos="0 0 0.9">
    <body name="door" pos="-0.18 0.25 0.1">
      <joint name="door_joint" type="hinge" axis="0 0 1" range="-2.094 0"/>
      <geom name="panel" type="box" size="0.13 0.013 0.09" pos="0.13 -0.014 0"/>
      <geom name="handle" type="box" size="0.01 0.02 0.06" pos="0.24 -0.05 0"/>
    </body>
  </body></worldbody></mujoco>"""


@pytest.mark.parametrize("q", [0.0, -1.58, -1.9])
def test_door_state_direction_follows_the_panel_not_the_handle(q):
    m = _motion(DOOR)
    m.data.qpos[0] = q
    mujoco.mj_forward(m.model, m.data)
    qpos, anchor, axis_z, length, u, panel = door_state(m, "door_joint")
    assert qpos == pytest.approx(q)
    assert axis_z == 1.0
    np.testing.assert_allclose(anchor[:2], [-0.18, 0.25], atol=1e-9)
    np.testing.assert_allclose(u, [np.cos(q), np.sin(q)], atol=1e-9)  # the panel's long axis, away
    assert panel.shape == (8, 3)
    assert length > 0.26  # to the farthest corner, handle included


class _RegionScene:
    """A box region (a microwave cavity) at y 0.35, 24 × 17 cm."""

    def region_box(self, name):
        return Box(center=np.array([0.0, 0.35, 1.0]), rotation=np.eye(3), half=np.array([0.12, 0.085, 0.08]))


@pytest.mark.parametrize(
    ("start", "entry", "plane"),
    [((0.0, 0.0, 0.9), (0.0, 1.0, 0.0), 0.265), ((0.3, 0.36, 0.9), (-1.0, 0.0, 0.0), -0.12)],
)
def test_opening_is_the_region_face_towards_the_object(start, entry, plane):
    e, p, total = opening(_RegionScene(), "cavity", np.array(start))
    np.testing.assert_allclose(e, entry)
    assert p == pytest.approx(plane)  # the opening plane's offset along the entry direction
    np.testing.assert_allclose(total, [0.12, 0.085, 0.08])


@pytest.mark.slow
@pytest.mark.parametrize("task_id", [2, 3, 9])
def test_articulated_task_experts_succeed_and_hold(task_id, one_thread, expert_episodes):
    results = expert_episodes(task_id, [0, 1, 2], max_steps=900)
    assert sum(r.success for r in results) >= 2
    assert sum(r.held_success for r in results) >= 2
