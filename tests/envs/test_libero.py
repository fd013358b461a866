"""The LIBERO TorchRL env: keys, shapes, dtypes, upright frames, init states, replayable states."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from flip_rl.envs.libero import make_libero_env
from flip_rl.envs.libero_tasks import init_states

SIZE = 32  # as in conftest.py


def test_keys_shapes_dtypes_and_privileged_access(pixel_env):
    td = pixel_env.reset()
    assert td["obs", "pixels"].shape == (2, 3, SIZE, SIZE) and td["obs", "pixels"].dtype == torch.uint8
    assert td["obs", "proprio"].shape == (15,) and td["obs", "proprio"].dtype == torch.float32
    assert td["obs", "sim_state"].shape == (123,) and td["obs", "sim_state"].dtype == torch.float64
    assert td["language_instruction"] == "put both the alphabet soup and the tomato sauce in the basket"
    assert td["success"].dtype == torch.bool and not td["success"].any()
    for key in ("done", "terminated", "truncated"):
        assert td[key].shape == (1,)
    assert pixel_env.action_spec.shape == (7,)
    raw = pixel_env.last_raw_obs
    assert "robot0_eef_pos" in raw and "alphabet_soup_1_pos" in raw
    assert pixel_env.raw_env.sim is pixel_env.raw_env.env.sim
    np.testing.assert_allclose(td["obs", "proprio"][:7].numpy(), raw["robot0_joint_pos"], rtol=1e-6)
    np.testing.assert_array_equal(td["obs", "sim_state"].numpy(), pixel_env.sim.get_state().flatten())
    # upright = MuJoCo's buffer (robosuite's opengl convention, row 0 at the bottom) flipped by rows only
    np.testing.assert_array_equal(
        td["obs", "pixels"][0].permute(1, 2, 0).numpy(), raw["agentview_image"][::-1]
    )


def test_check_env_specs(pixel_env):
    check_env_specs(pixel_env)


def test_fixed_init_state_settling_and_antialias(pixel_env):
    robosuite_env = pixel_env.raw_env.env
    robosuite_env.hard_reset = True  # LIBERO's default: every reset rebuilds the simulator and its renderer
    try:
        a = pixel_env.reset()["obs", "sim_state"]
        sim_a = pixel_env.sim
        b = pixel_env.reset()["obs", "sim_state"]
    finally:
        robosuite_env.hard_reset = False
    assert pixel_env.sim is not sim_a  # rebuilt ...
    assert pixel_env.sim.model.vis.quality.offsamples == 0  # ... and anti-aliasing is off again
    assert pixel_env.sim._render_context_offscreen.con.offSamples == 0
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # fixed init state 1, deterministic settling
    assert pixel_env.current_init_state_id == 1
    init = init_states("libero_10", 0)[1]
    dt = robosuite_env.control_timestep
    assert a[0].item() == pytest.approx(init[0] + 20 * dt)  # 20 settle steps, not recorded
    pixel_env.set_init_state_id(2)
    try:
        c = pixel_env.reset()["obs", "sim_state"]
    finally:
        pixel_env.set_init_state_id(1)
    assert not torch.allclose(a, c)


def test_replaying_states_reproduces_frames(pixel_env, renderer):
    """Re-rendering the recorded sim states gives the env's frames exactly (same size, views, no AA)."""
    torch.manual_seed(0)
    rollout = pixel_env.rollout(6, break_when_any_done=False)
    states = torch.cat([rollout["obs", "sim_state"], rollout["next", "obs", "sim_state"][-1:]])
    pixels = torch.cat([rollout["obs", "pixels"], rollout["next", "obs", "pixels"][-1:]])
    frames = renderer.render_rgb(states.numpy())  # T×V×H×W×3
    np.testing.assert_array_equal(frames, pixels.permute(0, 1, 3, 4, 2).numpy())
    assert (pixels[0] != pixels[-1]).any()  # the arm moved


def test_no_camera_env():
    env = make_libero_env(
        "libero_10", 0, views=(), init_state_id=0, max_episode_steps=5, env_kwargs={"hard_reset": False}
    )
    try:
        td = env.reset()
        assert ("obs", "pixels") not in td.keys(True)
        assert env.raw_env.env.sim._render_context_offscreen is None  # no renderer built at all
        check_env_specs(env)
        rollout = env.rollout(10, break_when_any_done=False)
        assert rollout["next", "truncated"][4].item() and rollout.shape[0] == 10
    finally:
        env.close()


def test_object_state_extends_proprio():
    """env.object_state: proprio = the 15 robot values, then LIBERO's object-state vector of that step."""
    from flip_rl.envs.observations import PROPRIO_DIM, proprio_from_raw_obs

    env = make_libero_env(
        "libero_10",
        5,
        views=(),
        init_state_id=0,
        max_episode_steps=5,
        object_state=True,
        env_kwargs={"hard_reset": False},
    )
    try:
        td = env.rand_step(env.reset())
        raw = env.last_raw_obs
        n_objects = raw["object-state"].shape[0]
        assert n_objects == 28  # task 5: the book and the mug, 14 values each
        proprio = td["next", "obs", "proprio"]
        assert proprio.shape == (PROPRIO_DIM + n_objects,)
        assert env.observation_spec["obs", "proprio"].shape == proprio.shape
        assert torch.equal(proprio[:PROPRIO_DIM], torch.from_numpy(proprio_from_raw_obs(raw)))
        assert torch.allclose(proprio[PROPRIO_DIM:], torch.from_numpy(raw["object-state"]).float())
        assert torch.allclose(
            proprio[PROPRIO_DIM : PROPRIO_DIM + 3], torch.from_numpy(raw["black_book_1_pos"]).float()
        )
        check_env_specs(env)
    finally:
        env.close()
