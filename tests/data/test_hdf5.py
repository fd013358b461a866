"""LIBERO HDF5 layout: round trip, atomic append, and clear errors on malformed files."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flip_rl.data.hdf5 import (
    HDF5FormatError,
    append_libero_hdf5,
    episode_from_rows,
    libero_header,
    load_episodes,
    validate_libero_hdf5,
    write_libero_hdf5,
)
from flip_rl.data.schema import ACTION, DONE, LANGUAGE, PIXELS, PROPRIO, SIM_STATE, STEP, SUCCESS
from flip_rl.errors import InputError

VIEWS = ("agentview", "robot0_eye_in_hand")
LANG = "put both the alphabet soup and the tomato sauce in the basket"


def _rows(t: int = 5, size: int = 8, seed: int = 0, success: bool = True) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    proprio = torch.rand(t, 15, generator=g) * 0.5
    rows = TensorDict(
        {
            PIXELS: torch.randint(0, 256, (t, len(VIEWS), 3, size, size), generator=g, dtype=torch.uint8),
            PROPRIO: proprio,
            SIM_STATE: torch.rand(t, 12, generator=g, dtype=torch.float64),
            ACTION: torch.rand(t, 7, generator=g) * 2 - 1,
            SUCCESS: torch.zeros(t, dtype=torch.bool),
        },
        batch_size=[t],
    )
    rows[SUCCESS][-1] = success
    return rows


def _header(size: int = 8) -> dict:
    return libero_header(
        bddl_file="/somewhere/libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket.bddl",
        language=LANG,
        problem_name="libero_living_room_tabletop_manipulation",
        image_size=size,
        views=VIEWS,
    )


@pytest.fixture
def demo_file(tmp_path):
    path = tmp_path / "task_demo.hdf5"
    eps = [episode_from_rows(_rows(5 + i, seed=i), views=VIEWS, attrs={"init_state_id": i}) for i in range(3)]
    write_libero_hdf5(path, eps, _header())
    return path


def test_layout_matches_libero(demo_file):
    with h5py.File(demo_file) as f:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == LANG
        assert json.loads(data.attrs["env_args"])["env_kwargs"]["camera_heights"] == 8
        assert data.attrs["macros_image_convention"] == "opengl"
        assert data.attrs["num_demos"] == 3 and data.attrs["total"] == 5 + 6 + 7
        d = data["demo_1"]
        assert d["actions"].shape == (6, 7) and d["states"].shape == (6, 12)
        assert d["robot_states"].shape == (6, 9)
        assert d["obs/agentview_rgb"].shape == (6, 8, 8, 3) and d["obs/agentview_rgb"].dtype == np.uint8
        assert d["obs/eye_in_hand_rgb"].shape == (6, 8, 8, 3)
        for key, n in {
            "gripper_states": 2,
            "joint_states": 7,
            "ee_states": 6,
            "ee_pos": 3,
            "ee_ori": 3,
        }.items():
            assert d["obs"][key].shape == (6, n)
        assert d.attrs["num_samples"] == 6 and d.attrs["init_state"].shape == (12,)
        assert list(d["rewards"][:]) == [0] * 5 + [1] and list(d["dones"][:]) == [0] * 5 + [1]


def test_round_trip_rows(demo_file):
    episodes = list(load_episodes(demo_file))
    assert [m["demo"] for m, _ in episodes] == ["demo_0", "demo_1", "demo_2"]
    for i, (meta, rows) in enumerate(episodes):
        ref = _rows(5 + i, seed=i)
        assert rows.batch_size == ref.batch_size
        assert torch.equal(rows[PIXELS], ref[PIXELS])  # upright in, upright out
        assert torch.allclose(rows[PROPRIO], ref[PROPRIO], atol=1e-6)
        assert torch.equal(rows[SIM_STATE], ref[SIM_STATE])
        assert torch.allclose(rows[ACTION], ref[ACTION])
        assert torch.equal(rows[STEP], torch.arange(5 + i))
        assert rows[SUCCESS][-1] and not rows[SUCCESS][:-1].any()
        assert rows[DONE][-1] and not rows[DONE][:-1].any()
        assert rows[LANGUAGE] == LANG
        assert meta["language_instruction"] == LANG and meta["init_state_id"] == i
        assert meta["num_samples"] == 5 + i and meta["views"] == list(VIEWS) and meta["image_size"] == 8
        assert meta["task_name"].startswith("LIVING_ROOM_SCENE2")


def test_stored_frames_are_upside_down(demo_file):
    _, rows = next(load_episodes(demo_file))
    with h5py.File(demo_file) as f:
        stored = f["data/demo_0/obs/agentview_rgb"][:]
    upright = rows[PIXELS][:, 0].permute(0, 2, 3, 1).numpy()
    np.testing.assert_array_equal(stored, upright[:, ::-1])  # rows flipped, columns not


def test_view_subset_and_max_episodes(demo_file):
    out = list(load_episodes(demo_file, views=["robot0_eye_in_hand"], max_episodes=2))
    assert len(out) == 2 and out[0][1][PIXELS].shape == (5, 1, 3, 8, 8)
    assert not out[0][0]["rerendered"]


def test_append_keeps_old_episodes(demo_file):
    append_libero_hdf5(demo_file, [episode_from_rows(_rows(4, seed=9), views=VIEWS)], _header())
    summary = validate_libero_hdf5(demo_file)
    assert summary.demos == ["demo_0", "demo_1", "demo_2", "demo_3"] and summary.num_samples[-1] == 4
    with h5py.File(demo_file) as f:
        assert f["data"].attrs["num_demos"] == 4 and f["data"].attrs["total"] == 22
    assert not list(demo_file.parent.glob(".*tmp"))


def test_interrupted_write_leaves_old_file(demo_file):
    before = demo_file.read_bytes()
    bad = episode_from_rows(_rows(4), views=VIEWS)
    bad["actions"] = object()  # h5py cannot write this
    with pytest.raises(TypeError):
        append_libero_hdf5(demo_file, [bad], _header())
    assert demo_file.read_bytes() == before
    assert not list(demo_file.parent.glob(".*tmp"))


def _corrupt(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


@pytest.mark.parametrize(
    "mutate, demo, key",
    [
        (lambda f: f["data/demo_1/obs"].__delitem__("eye_in_hand_rgb"), "demo_1", None),
        (lambda f: f["data/demo_2"].__delitem__("states"), "demo_2", "states"),
        (lambda f: f["data/demo_0/obs"].__delitem__("joint_states"), "demo_0", "joint_states"),
        (lambda f: f["data"].attrs.__delitem__("problem_info"), None, "problem_info"),
    ],
)
def test_missing_key_is_named(demo_file, mutate, demo, key):
    _corrupt(demo_file, mutate)
    with pytest.raises(HDF5FormatError) as e:
        validate_libero_hdf5(demo_file)
    assert isinstance(e.value, InputError)
    msg = str(e.value)
    assert str(demo_file) in msg
    if demo:
        assert demo in msg
    if key:
        assert key in msg


def test_wrong_shape_is_named(demo_file):
    def mutate(f):
        del f["data/demo_1/actions"]
        f["data/demo_1"].create_dataset("actions", data=np.zeros((6, 6)))

    _corrupt(demo_file, mutate)
    with pytest.raises(HDF5FormatError, match=r"demo_1.*'actions'.*expected T×7"):
        validate_libero_hdf5(demo_file)


def test_length_mismatch_is_named(demo_file):
    def mutate(f):
        del f["data/demo_0/obs/agentview_rgb"]
        f["data/demo_0/obs"].create_dataset("agentview_rgb", data=np.zeros((4, 8, 8, 3), np.uint8))

    _corrupt(demo_file, mutate)
    with pytest.raises(HDF5FormatError, match=r"demo_0.*agentview_rgb.*expected 5 steps"):
        validate_libero_hdf5(demo_file)


def test_truncated_file_is_named(demo_file, tmp_path):
    cut = tmp_path / "cut.hdf5"
    raw = demo_file.read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(HDF5FormatError, match="cut.hdf5"):
        validate_libero_hdf5(cut)


def test_not_hdf5_and_missing(tmp_path):
    junk = tmp_path / "junk.hdf5"
    junk.write_text("hello")
    with pytest.raises(HDF5FormatError, match="junk.hdf5"):
        validate_libero_hdf5(junk)
    with pytest.raises(HDF5FormatError, match="no such file"):
        validate_libero_hdf5(tmp_path / "nope.hdf5")


def test_round_trip_object_state(tmp_path):
    """Proprio longer than LIBERO's 15 values (env.object_state) keeps its extra columns in obs/object."""
    rows = _rows(6, seed=3)
    extra = torch.rand(6, 4, generator=torch.Generator().manual_seed(1))
    rows.set(PROPRIO, torch.cat([rows.get(PROPRIO), extra], -1))
    path = tmp_path / "object_state_demo.hdf5"
    write_libero_hdf5(path, [episode_from_rows(rows, views=VIEWS)], _header())
    with h5py.File(path) as f:
        assert f["data/demo_0/obs/object"].shape == (6, 4)
        assert f["data/demo_0/obs/joint_states"].shape == (6, 7)
    ((meta, back),) = list(load_episodes(path))
    assert meta["proprio_dim"] == 19
    assert torch.allclose(back[PROPRIO], rows[PROPRIO], atol=1e-6)
