"""`flip-rl annotate`: LIBERO HDF5 and plain videos into a clip store, resumable per episode."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flip_rl.annotate.pipeline import annotate_hdf5, annotate_video, read_video
from flip_rl.cli import main
from flip_rl.config import AnnotateConfig, DataConfig
from flip_rl.data import schema as S
from flip_rl.data.hdf5 import episode_from_rows, libero_header, write_libero_hdf5
from flip_rl.data.store import ClipStore
from flip_rl.errors import InputError

VIEWS = ("agentview", "robot0_eye_in_hand")
BDDL = "/elsewhere/libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket.bddl"
LANG = "put both the alphabet soup and the tomato sauce in the basket"
DATA = DataConfig(language_encoder="hash:16", val_episodes_per_task=1)


def _moving_texture(t_len: int, size: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur((rng.random((128, 128, 3)) * 255).astype(np.uint8), (0, 0), 1.2)
    return np.stack([big[20 + t : 20 + t + size, 30 : 30 + size] for t in range(t_len)])  # T×H×W×3


def _write_demos(path, n: int = 3, size: int = 32) -> None:
    eps = []
    for i in range(n):
        t = 8 + i
        video = _moving_texture(t, size, i)
        pixels = torch.from_numpy(np.ascontiguousarray(video.transpose(0, 3, 1, 2)))[:, None].repeat(
            1, 2, 1, 1, 1
        )
        rows = TensorDict(
            {
                S.PIXELS: pixels,
                S.PROPRIO: torch.rand(t, 15) * 0.1,
                S.SIM_STATE: torch.rand(t, 12, dtype=torch.float64),
                S.ACTION: torch.rand(t, 7),
                S.SUCCESS: torch.arange(t) == t - 1,
            },
            batch_size=[t],
        )
        eps.append(episode_from_rows(rows, views=VIEWS, attrs={"init_state_id": 20 + i}))
    header = libero_header(
        bddl_file=BDDL,
        language=LANG,
        problem_name="libero_living_room_tabletop_manipulation",
        image_size=size,
        views=VIEWS,
    )
    write_libero_hdf5(path, eps, header)


def test_hdf5_to_store_with_opencv_and_resume(tmp_path) -> None:
    _write_demos(tmp_path / "demos" / "task_demo.hdf5")
    _write_demos(tmp_path / "demos" / "failures" / "task_failures.hdf5", n=1)  # collect's failures: skipped
    cfg = AnnotateConfig(grid=4, horizon=3, tracker="opencv")
    report = annotate_hdf5([tmp_path / "demos"], tmp_path / "store", cfg, DATA, progress=False)
    assert report.added == 3 and report.frames == 8 + 9 + 10 and not report.failed
    store = ClipStore.open(tmp_path / "store", history=2)
    assert store.meta["views"] == list(VIEWS) and store.meta["grid"] == 4 and store.meta["horizon"] == 3
    assert store.meta["proprio_dim"] == 15 and store.episode_ids("val") == [0]
    ep = store.episode(1)
    assert ep[S.FLOW_POINTS].shape == (9, 2, 3, 16, 2) and ep[S.SIM_STATE].shape == (9, 12)
    # the texture moves up by 1 px per frame: the tracks say so
    dv = (ep[S.FLOW_POINTS][:-3, 0, 2, :, 1] - ep[S.FLOW_POINTS][:-3, 0, 0, :, 1]).median()
    assert abs(float(dv) + 2.0) < 0.3
    assert ep[S.ACTION_MASK].all() and store.episodes[1]["demo"] == "demo_1"
    # the init state each demo started from, as collection records it in the HDF5 attrs
    assert [e["init_state_id"] for e in store.episodes] == [20, 21, 22]
    again = annotate_hdf5([tmp_path / "demos"], tmp_path / "store", cfg, DATA, progress=False)
    assert again.added == 0 and again.skipped == 3 and len(ClipStore.open(tmp_path / "store")) == 27
    # a rerun at another size is refused rather than mixing shapes
    with pytest.raises(InputError, match="image_size"):
        annotate_hdf5([tmp_path / "demos"], tmp_path / "store", cfg, DATA, image_size=16, progress=False)


def test_video_folder_and_mp4(tmp_path) -> None:
    video = _moving_texture(7, 40, 3)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(video):
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    assert np.array_equal(read_video(folder), video)
    cfg = AnnotateConfig(grid=4, horizon=3, tracker="opencv")
    rep = annotate_video(folder, "push the texture", tmp_path / "vs", cfg, DATA, image_size=32)
    store = ClipStore.open(tmp_path / "vs")
    assert rep.added == 1 and store.meta["views"] == ["video"] and store.meta["image_size"] == 32
    assert not store.episode(0)[S.ACTION_MASK].any() and store.episode_ids("train") == [0]
    mp4 = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), 10, (40, 40))
    for f in video:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    assert read_video(mp4).shape == (7, 40, 40, 3)
    rc = main(
        ["annotate", "--video", str(mp4), "--language", "push the texture", "--tracker", "opencv",
         "--grid", "4", "--horizon", "3", "--image-size", "32", "--out", str(tmp_path / "vs")]
    )  # fmt: skip
    assert rc == 0 and len(ClipStore.open(tmp_path / "vs").episodes) == 2


def test_bad_annotate_inputs(tmp_path, capsys) -> None:
    cfg = AnnotateConfig(tracker="sim")
    with pytest.raises(InputError, match="simulator states"):
        annotate_video(tmp_path, "x", tmp_path / "s", cfg, DATA)
    with pytest.raises(InputError, match="language"):
        annotate_video(tmp_path, "", tmp_path / "s", AnnotateConfig(tracker="opencv"), DATA)
    assert main(["annotate", "--hdf5", str(tmp_path / "missing"), "--out", str(tmp_path / "s")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_sim_tracker_pipeline_on_a_real_scene(tmp_path) -> None:
    """A short real LIBERO-10 task-0 demo (arm moving) → sim-annotated store, re-rendered at another size."""
    from flip_rl.envs.libero_tasks import get_task, init_states
    from flip_rl.envs.replay import StateRenderer

    task = get_task("libero_10", 0)
    r = StateRenderer("libero_10", 0, image_size=32)
    env = r.raw_env
    env.set_state(init_states("libero_10", 0)[0])
    env.sim.forward()
    states, actions = [], []
    for _ in range(10):
        a = np.zeros(7, np.float32)
        a[0], a[2] = 0.8, -0.5
        states.append(env.sim.get_state().flatten())
        actions.append(a)
        env.step(a)
    states = np.array(states)
    pixels = torch.from_numpy(np.ascontiguousarray(r.render_rgb(states).transpose(0, 1, 4, 2, 3)))
    r.close()
    rows = TensorDict(
        {
            S.PIXELS: pixels,
            S.PROPRIO: torch.zeros(10, 15),
            S.SIM_STATE: torch.from_numpy(states),
            S.ACTION: torch.from_numpy(np.array(actions)),
            S.SUCCESS: torch.arange(10) == 9,
        },
        batch_size=[10],
    )
    header = libero_header(
        bddl_file=task.bddl_file, language=task.language, problem_name="libero", image_size=32, views=VIEWS
    )
    write_libero_hdf5(tmp_path / "d" / "t_demo.hdf5", [episode_from_rows(rows, views=VIEWS)], header)
    cfg = AnnotateConfig(grid=4, horizon=4, tracker="sim")
    rep = annotate_hdf5([tmp_path / "d"], tmp_path / "s", cfg, DATA, image_size=48, progress=False)
    assert rep.added == 1
    ep = ClipStore.open(tmp_path / "s").episode(0)
    assert ep[S.PIXELS].shape == (10, 2, 3, 48, 48) and ep[S.FLOW_POINTS].shape == (10, 2, 4, 16, 2)
    eye = ep[S.FLOW_POINTS][:6, 1]
    assert (eye[:, -1] - eye[:, 0]).norm(dim=-1).mean() > 0.5  # the wrist camera moved, its tracks too
