"""Jointless bodies: the env records where it placed them, and a re-render shows them there."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flip_rl.data.hdf5 import episode_from_rows, libero_header, load_episodes, write_libero_hdf5
from flip_rl.data.schema import ACTION, FIXTURE_POSE, PIXELS, PROPRIO, SIM_STATE, SUCCESS
from flip_rl.envs import StateRenderer, make_libero_env
from flip_rl.envs.fixtures import (
    fixture_names,
    fixture_poses,
    fixture_poses_from_xml,
    set_fixture_poses,
    xml_with_fixture_poses,
)
from flip_rl.envs.libero_tasks import get_task
from flip_rl.errors import InputError

TASK = 5  # the desk caddy of LIBERO-10 task 5 has no joint: LIBERO places it anew at every reset
SIZE = 32


@pytest.fixture(scope="module")
def episodes():
    """Resets of task 5 at one init state under two env seeds, whose caddies LIBERO placed apart, and one
    more reset at the first seed after other episodes (first, second, again)."""
    env = make_libero_env("libero_10", TASK, image_size=SIZE, init_state_id=0)
    try:
        env.set_seed(3)
        first = env.reset()
        for seed in range(4, 14):
            env.set_seed(seed)
            second = env.reset()
            if np.abs(second[FIXTURE_POSE].numpy() - first[FIXTURE_POSE].numpy()).max() > 1e-3:
                break
        else:
            pytest.fail("ten seeds placed the caddy at the same pose")
        np.random.seed(123)  # whatever NumPy's generator holds, the reset reseeds it
        env.set_seed(3)
        env.reset()
        again = env.reset()
        return first, second, again
    finally:
        env.close()


def test_the_same_init_state_and_seed_give_the_same_caddy(episodes):
    first, second, again = episodes
    assert np.array_equal(again[FIXTURE_POSE].numpy(), first[FIXTURE_POSE].numpy())
    assert np.array_equal(again[PIXELS].numpy(), first[PIXELS].numpy())


@pytest.fixture(scope="module")
def scene():
    renderer = StateRenderer("libero_10", TASK, image_size=SIZE)
    yield renderer
    renderer.close()


def _frames(renderer, td):
    return renderer.render_rgb(td[SIM_STATE].numpy()[None])[0].transpose(0, 3, 1, 2)


def test_env_records_the_caddy_pose(episodes, scene):
    first, second, _ = episodes
    names = fixture_names(scene.sim.model)
    assert "desk_caddy_1_main" in names
    assert first[FIXTURE_POSE].shape == (len(names), 7)
    moved = np.abs(second[FIXTURE_POSE] - first[FIXTURE_POSE]).numpy().max(axis=1)
    assert [names[k] for k in np.flatnonzero(moved > 1e-3)] == ["desk_caddy_1_main"]
    # the same init state: the state vector cannot say where the caddy is
    assert np.allclose(first[SIM_STATE][1:], second[SIM_STATE][1:], atol=0.05)


def test_rerender_with_the_episodes_poses_matches_its_frames(episodes, scene):
    for td in episodes[:2]:
        scene.set_fixture_poses(td[FIXTURE_POSE].numpy())
        assert np.array_equal(_frames(scene, td), td[PIXELS].numpy())


def test_rerender_without_them_shows_the_caddy_elsewhere(episodes, scene):
    first, second, _ = episodes
    scene.set_fixture_poses(first[FIXTURE_POSE].numpy())
    wrong = _frames(scene, second)  # the second episode's state in the first episode's scene
    assert np.abs(wrong.astype(int) - second[PIXELS].numpy().astype(int)).mean() > 0.1


def test_model_file_round_trip(episodes, scene):
    model = scene.sim.model
    xml = scene.raw_env.env.model.get_xml()
    pose = episodes[1][FIXTURE_POSE].numpy()
    placed = xml_with_fixture_poses(xml, fixture_names(model), pose)
    assert np.allclose(fixture_poses_from_xml(placed, model), pose, atol=1e-12)
    scene.set_fixture_poses_from_xml(placed)
    assert np.array_equal(_frames(scene, episodes[1]), episodes[1][PIXELS].numpy())


def test_bad_input_is_named(scene):
    model = scene.sim.model
    before = fixture_poses(model).copy()
    with pytest.raises(InputError, match="expected \\(3, 7\\)"):
        set_fixture_poses(model, np.zeros((2, 7)))
    with pytest.raises(InputError, match="NaN"):
        set_fixture_poses(model, np.full((3, 7), np.nan))
    assert np.array_equal(fixture_poses(model), before)  # nothing half-written
    with pytest.raises(InputError, match="not valid MJCF"):
        fixture_poses_from_xml("<mujoco><worldbody>", model)
    with pytest.raises(InputError, match="no world-level body 'nope'"):
        xml_with_fixture_poses("<mujoco><worldbody/></mujoco>", ["nope"], np.zeros((1, 7)))
    with pytest.raises(InputError, match="pos='1 2'"):
        fixture_poses_from_xml(
            '<mujoco><worldbody><body name="desk_caddy_1_main" pos="1 2"/></worldbody></mujoco>', model
        )


def test_hdf5_rerender_places_fixtures_from_model_file(episodes, scene, tmp_path):
    """``load_episodes`` re-renders a demo in the scene its ``model_file`` describes, whatever the renderer
    showed before."""
    first, second, _ = episodes
    task = get_task("libero_10", TASK)
    rows = TensorDict(
        {
            PIXELS: second[PIXELS][None],
            PROPRIO: second[PROPRIO][None],
            SIM_STATE: second[SIM_STATE][None],
            ACTION: torch.zeros(1, 7),
            SUCCESS: torch.tensor([True]),
        },
        batch_size=[1],
    )
    xml = xml_with_fixture_poses(
        scene.raw_env.env.model.get_xml(), fixture_names(scene.sim.model), second[FIXTURE_POSE].numpy()
    )
    header = libero_header(
        bddl_file=task.bddl_file, language=task.language, problem_name="p", image_size=SIZE, views=scene.views
    )
    path = tmp_path / "demo.hdf5"
    write_libero_hdf5(path, [episode_from_rows(rows, views=scene.views, model_file=xml)], header)

    scene.set_fixture_poses(first[FIXTURE_POSE].numpy())  # the wrong scene, until the demo's is read
    cache = {(Path(task.bddl_file).name, tuple(scene.views)): scene}
    try:
        _, loaded = next(load_episodes(path, image_size=SIZE // 2, renderers=cache))
        scene.set_fixture_poses(second[FIXTURE_POSE].numpy())
        expected = scene.render_rgb(second[SIM_STATE].numpy()[None]).transpose(0, 1, 4, 2, 3)
    finally:
        scene.set_image_size(SIZE)
    assert np.array_equal(loaded[PIXELS].numpy(), expected)
