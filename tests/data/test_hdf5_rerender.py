"""Re-rendering LIBERO HDF5 episodes from their states, and ``flip-rl import`` on good and bad files."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flip_rl.cli import main
from flip_rl.data.hdf5 import episode_from_rows, libero_header, load_episodes, validate_libero_hdf5
from flip_rl.data.schema import ACTION, PIXELS, PROPRIO, SIM_STATE, SUCCESS
from flip_rl.envs.libero_tasks import get_task, init_states

VIEWS = ("agentview", "robot0_eye_in_hand")
BIG, SMALL = 32, 16  # stand-ins for LIBERO's 128 px and our 64 px (the slow test uses those)


def _renderer(size):
    from flip_rl.envs.replay import StateRenderer

    return StateRenderer("libero_10", 0, image_size=size, views=VIEWS)


@pytest.fixture
def renderers(renderer):
    """A load_episodes renderer cache holding the shared session renderer (tests/conftest.py)."""
    assert renderer.views == VIEWS
    return {(Path(get_task("libero_10", 0).bddl_file).name, VIEWS): renderer}


def _frames(renderers, size, states):
    (r,) = renderers.values()
    r.set_image_size(size)
    return r.render_rgb(states)


def _write(path, states, frames, size):
    t = states.shape[0]
    rows = TensorDict(
        {
            PIXELS: torch.from_numpy(frames).permute(0, 1, 4, 2, 3),
            PROPRIO: torch.zeros(t, 15),
            SIM_STATE: torch.from_numpy(states),
            ACTION: torch.zeros(t, 7),
            SUCCESS: torch.tensor([False] * (t - 1) + [True]),
        },
        batch_size=[t],
    )
    task = get_task("libero_10", 0)
    header = libero_header(
        bddl_file=task.bddl_file, language=task.language, problem_name="p", image_size=size, views=VIEWS
    )
    from flip_rl.data.hdf5 import write_libero_hdf5

    write_libero_hdf5(path, [episode_from_rows(rows, views=VIEWS)], header)


def test_rerender_down_and_back_up(tmp_path, renderers):
    states = init_states("libero_10", 0)[:3]
    big = _frames(renderers, BIG, states)
    src = tmp_path / "big.hdf5"
    _write(src, states, big, BIG)

    ((meta, rows),) = load_episodes(src, image_size=SMALL, renderers=renderers)
    assert meta["rerendered"] and rows[PIXELS].shape == (3, 2, 3, SMALL, SMALL)
    np.testing.assert_array_equal(
        rows[PIXELS].permute(0, 1, 3, 4, 2).numpy(), _frames(renderers, SMALL, states)
    )
    small = tmp_path / "small.hdf5"
    _write(small, rows[SIM_STATE].numpy(), rows[PIXELS].permute(0, 1, 3, 4, 2).numpy(), SMALL)

    ((meta, back),) = load_episodes(small, image_size=BIG, renderers=renderers)
    np.testing.assert_array_equal(back[PIXELS].permute(0, 1, 3, 4, 2).numpy(), big)  # exactly the original
    # a single view, re-rendered at the file's own size, is the file's frames
    ((meta, one),) = load_episodes(src, views=["robot0_eye_in_hand"])
    assert not meta["rerendered"]
    np.testing.assert_array_equal(one[PIXELS][:, 0].permute(0, 2, 3, 1).numpy(), big[:, 1])


def test_state_size_mismatch_is_named(tmp_path, renderers):
    bad = tmp_path / "bad.hdf5"
    _write(bad, np.zeros((2, 50)), np.zeros((2, 2, BIG, BIG, 3), np.uint8), BIG)
    with pytest.raises(Exception, match=r"bad.hdf5.*demo_0.*states"):
        list(load_episodes(bad, image_size=SMALL, renderers=renderers))


def test_cli_import_reports_bad_files_and_imports_the_rest(tmp_path, renderers, capsys):
    states = init_states("libero_10", 0)[:2]
    frames = _frames(renderers, BIG, states)
    good = tmp_path / "in" / "good.hdf5"
    good.parent.mkdir()
    _write(good, states, frames, BIG)
    broken = tmp_path / "in" / "broken.hdf5"
    _write(broken, states, frames, BIG)
    with h5py.File(broken, "a") as f:
        del f["data/demo_0/obs/ee_pos"]
    out = tmp_path / "out"
    rc = main(["import", str(tmp_path / "in"), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 1
    assert "broken.hdf5" in text and "demo_0" in text and "ee_pos" in text
    assert "imported 1/2 files" in text
    s = validate_libero_hdf5(out / "good.hdf5")
    assert s.image_size == BIG and s.num_samples == [2]
    ((_, rows),) = load_episodes(out / "good.hdf5")
    np.testing.assert_array_equal(rows[PIXELS].permute(0, 1, 3, 4, 2).numpy(), frames)
    assert not (out / "broken.hdf5").exists()


@pytest.mark.slow
def test_official_size_128_to_64_and_back(tmp_path):
    """LIBERO's released files are 128 px: one of ours at 128 px re-renders to 64 px and back, exactly."""
    states = init_states("libero_10", 0)[:4]
    r128 = _renderer(128)
    big = r128.render_rgb(states)
    r128.close()
    _write(tmp_path / "a.hdf5", states, big, 128)
    assert (
        main(["import", str(tmp_path / "a.hdf5"), "--out", str(tmp_path / "64"), "--image-size", "64"]) == 0
    )
    assert validate_libero_hdf5(tmp_path / "64" / "a.hdf5").image_size == 64
    assert (
        main(
            ["import", str(tmp_path / "64" / "a.hdf5"), "--out", str(tmp_path / "128"), "--image-size", "128"]
        )
        == 0
    )
    ((_, rows),) = load_episodes(tmp_path / "128" / "a.hdf5")
    np.testing.assert_array_equal(rows[PIXELS].permute(0, 1, 3, 4, 2).numpy(), big)
