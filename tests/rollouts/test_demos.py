"""Demo collection write path with a stand-in expert: successes vs failures, layout, resume, atomicity."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from libero.libero.envs.env_wrapper import ControlEnv

from flip_rl.config import CollectConfig, EnvConfig
from flip_rl.data.hdf5 import load_episodes, validate_libero_hdf5
from flip_rl.data.schema import PIXELS
from flip_rl.rollouts.demos import ExpertEnvFactory, collect_demos, expert_action_policy

from .stand_in_expert import DescendingExpert

TASK = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
SIZE = 16


class StandInExpert(DescendingExpert):
    """Moves the arm down a little; 'succeeds' (see the patched check_success) on even init states."""


def test_expert_inside_the_env_drives_a_plain_policy():
    """The env emits the expert's next action; the stateless policy copies it (any collector/process)."""
    from torchrl.envs.utils import check_env_specs

    env = ExpertEnvFactory(
        "libero_10",
        0,
        [5],
        settle_steps=2,
        max_steps=50,
        idle_steps=2,
        env_kwargs={"hard_reset": False},
        expert_factory=lambda s, t: StandInExpert(TASK),
    )()
    try:
        check_env_specs(env)
        rollout = env.rollout(50, expert_action_policy())
        assert rollout.shape[0] == 8  # 6 plan steps, then truncated 2 steps later
        assert rollout["next", "truncated"][-1].item() and not rollout["next", "success"].any()
        expected = torch.tensor([0.0, 0.0, -0.3, 0.0, 0.0, 0.0, -1.0])
        assert torch.equal(rollout["action"], expected.expand(8, 7))
        assert (rollout["init_state_id"] == 5).all()
    finally:
        env.close()


def _noisy_rollout(init_state: int, noise, follow_noisy: bool = True):
    env = ExpertEnvFactory(
        "libero_10",
        0,
        [init_state],
        settle_steps=2,
        max_steps=50,
        idle_steps=2,
        env_kwargs={"hard_reset": False},
        expert_factory=lambda s, t: StandInExpert(TASK),
        expert_noise=noise,
        expert_noise_correlation=0.5,
    )()
    try:
        return env.rollout(50, expert_action_policy(noisy=follow_noisy))
    finally:
        env.close()


def test_exploration_noise_moves_the_executed_action_not_the_label():
    """With expert_noise the env executes label + AR(1) noise (arm only), the same for the same init state."""
    first = _noisy_rollout(5, 0.1)
    label = torch.tensor([0.0, 0.0, -0.3, 0.0, 0.0, 0.0, -1.0]).expand(first.shape[0], 7)
    assert torch.equal(first["expert_action"], label)
    assert torch.equal(first["action"], first["expert_executed_action"])
    noise = first["action"] - label
    assert torch.equal(noise[:, 6], torch.zeros(first.shape[0]))  # the gripper gets none
    assert 0.02 < noise[:, :6].std() < 0.3 and (noise[:, :6].abs() > 0).all()
    assert torch.equal(_noisy_rollout(5, 0.1)["action"], first["action"])  # seeded by the init state
    assert not torch.equal(_noisy_rollout(6, 0.1)["action"], first["action"])
    # and the state followed the executed action: the arm went elsewhere than without noise
    clean = _noisy_rollout(5, [0.0] * 7, follow_noisy=False)
    assert "expert_executed_action" not in clean.keys()
    assert torch.equal(clean["action"], label[: clean.shape[0]])
    assert not torch.allclose(clean["next", "obs", "proprio"][-1], first["next", "obs", "proprio"][-1])


def test_bad_exploration_noise_is_named():
    from flip_rl.errors import InputError

    with pytest.raises(InputError, match="expert_noise="):
        _noisy_rollout(5, [0.1, 0.1])
    with pytest.raises(InputError, match="expert_noise="):
        _noisy_rollout(5, -0.1)


@pytest.fixture
def fake_success(monkeypatch):
    """Success after 4 expert steps on even init-state ids (the init state's first qpos value tags it)."""
    state = {"expert": None}

    def factory(suite, task_id):
        state["expert"] = StandInExpert(TASK)
        return state["expert"]

    def check_success(self):
        e = state["expert"]
        return e is not None and e.steps >= 4 and state.get("even", False)

    monkeypatch.setattr(ControlEnv, "check_success", check_success)
    return factory, state


def test_collect_writes_successes_and_failures_and_resumes(tmp_path, fake_success, monkeypatch):
    factory, state = fake_success
    from flip_rl.envs import libero as libero_mod

    original = libero_mod.FlipLiberoEnv._select_init_state

    def select(self):  # mark even init states as the succeeding ones
        out = original(self)
        state["even"] = self._current_init_state_index % 2 == 0
        return out

    monkeypatch.setattr(libero_mod.FlipLiberoEnv, "_select_init_state", select)
    cfg = CollectConfig(max_steps=12, steps_after_finished=2, frames_per_batch=8, max_attempts_factor=2)
    kwargs = dict(
        image_size=SIZE,
        views=["agentview", "robot0_eye_in_hand"],
        init_state_offset=3,
        collect_cfg=cfg,
        env_cfg=EnvConfig(settle_steps=2),
        expert_factory=factory,
        env_kwargs={"hard_reset": False},  # fast resets for this test
        progress=False,
        log=lambda s: None,
    )
    files = collect_demos("libero_10", [0], 1, out=tmp_path, **kwargs)
    demo = tmp_path / f"{TASK}_demo.hdf5"
    fails = tmp_path / "failures" / f"{TASK}_failures.hdf5"
    assert files == [demo]
    s = validate_libero_hdf5(demo)
    assert s.demos == ["demo_0"] and s.image_size == SIZE
    assert s.views == ["agentview", "robot0_eye_in_hand"]
    with h5py.File(demo) as f, h5py.File(fails) as g:
        d = f["data/demo_0"]
        assert d.attrs["init_state_id"] == 4  # 3 failed (odd), 4 succeeded
        assert d["actions"].shape == (4, 7)  # ends at the first successful step
        assert list(d["rewards"][:]) == [0, 0, 0, 1]
        assert f["data"].attrs["num_demos"] == 1
        fd = g["data/demo_0"]
        assert fd.attrs["init_state_id"] == 3 and not fd.attrs["success"]
        assert fd.attrs["failure"] == "expert finished without success"
        assert fd["actions"].shape[0] == 8  # 6 plan steps, then steps_after_finished=2 more
        assert fd["obs/agentview_rgb"].shape == (8, SIZE, SIZE, 3)

    # resume: two more demos; init states 3 and 4 are skipped, 5 fails, 6 succeeds, 7 fails, 8 succeeds
    collect_demos("libero_10", [0], 3, out=tmp_path, **kwargs)
    s = validate_libero_hdf5(demo)
    assert len(s.demos) == 3
    with h5py.File(demo) as f, h5py.File(fails) as g:
        assert [f[f"data/{d}"].attrs["init_state_id"] for d in s.demos] == [4, 6, 8]
        assert sorted(g[f"data/{d}"].attrs["init_state_id"] for d in g["data"]) == [3, 5, 7]
    assert not list(tmp_path.rglob(".*.tmp"))

    # the demos load back as schema rows; frames are the re-rendered, upright ones
    meta, rows = next(load_episodes(demo))
    assert rows[PIXELS].shape == (4, 2, 3, SIZE, SIZE) and meta["task_id"] == 0
    # a rerun with enough demos does nothing
    before = demo.stat().st_mtime_ns
    collect_demos("libero_10", [0], 3, out=tmp_path, **kwargs)
    assert demo.stat().st_mtime_ns == before


@pytest.mark.slow
def test_real_expert_collects_a_successful_demo(tmp_path):
    """`flip-rl collect` end to end with the task-0 scripted expert (one episode, 32 px)."""
    from flip_rl.cli import main

    assert (
        main(["collect", "--task", "0", "--episodes", "1", "--image-size", "32", "--out", str(tmp_path)]) == 0
    )
    s = validate_libero_hdf5(tmp_path / f"{TASK}_demo.hdf5")
    assert len(s.demos) == 1 and s.image_size == 32
    meta, rows = next(load_episodes(tmp_path / f"{TASK}_demo.hdf5"))
    assert meta["success"] and bool(rows["success"][-1]) and meta["init_state_id"] == 0


def test_noisy_collection_stores_labels_and_executed_actions(tmp_path, fake_success, monkeypatch):
    factory, state = fake_success
    from flip_rl.envs import libero as libero_mod

    original = libero_mod.FlipLiberoEnv._select_init_state

    def select(self):
        out = original(self)
        state["even"] = True
        return out

    monkeypatch.setattr(libero_mod.FlipLiberoEnv, "_select_init_state", select)
    cfg = CollectConfig(max_steps=12, steps_after_finished=2, frames_per_batch=8, action_noise=[0.1])
    collect_demos(
        "libero_10",
        [0],
        1,
        out=tmp_path,
        image_size=SIZE,
        views=["agentview"],
        collect_cfg=cfg,
        env_cfg=EnvConfig(settle_steps=2),
        expert_factory=factory,
        env_kwargs={"hard_reset": False},
        progress=False,
        log=lambda s: None,
    )
    with h5py.File(tmp_path / f"{TASK}_demo.hdf5") as f:
        d = f["data/demo_0"]
        label = np.array([0.0, 0.0, -0.3, 0.0, 0.0, 0.0, -1.0])
        assert np.allclose(d["actions"][:], label, atol=1e-6)  # the policy learns the clean label
        executed = d["executed_actions"][:]
        assert executed.shape == d["actions"].shape and np.abs(executed - label)[:, :6].min() > 0
        assert list(d.attrs["action_noise"]) == [0.1]


def test_random_placements_are_seeded_by_id_and_never_evaluation_states(tmp_path, fake_success, monkeypatch):
    from flip_rl.envs.libero import RANDOM_PLACEMENT_BASE
    from flip_rl.errors import InputError

    factory, state = fake_success
    from flip_rl.envs import libero as libero_mod

    original = libero_mod.FlipLiberoEnv._select_init_state
    starts = {}

    def select(self):
        out = original(self)
        state["even"] = True
        return out

    monkeypatch.setattr(libero_mod.FlipLiberoEnv, "_select_init_state", select)
    kwargs = dict(
        image_size=SIZE,
        views=["agentview"],
        env_cfg=EnvConfig(settle_steps=2),
        expert_factory=factory,
        env_kwargs={"hard_reset": False},
        progress=False,
        log=lambda s: None,
    )
    cfg = CollectConfig(max_steps=12, steps_after_finished=2, frames_per_batch=8, placements="random")
    for run in ("a", "b"):
        collect_demos("libero_10", [0], 2, out=tmp_path / run, collect_cfg=cfg, init_state_offset=5, **kwargs)
        with h5py.File(tmp_path / run / f"{TASK}_demo.hdf5") as f:
            ids = [int(f[f"data/{d}"].attrs["init_state_id"]) for d in ("demo_0", "demo_1")]
            starts[run] = [f[f"data/{d}/states"][0] for d in ("demo_0", "demo_1")]
        assert ids == [RANDOM_PLACEMENT_BASE + 5, RANDOM_PLACEMENT_BASE + 6]
    assert np.array_equal(starts["a"][0][1:], starts["b"][0][1:])  # the same id places the objects alike
    assert not np.allclose(starts["a"][0][1:], starts["a"][1][1:])
    with pytest.raises(InputError, match="collect.placements='grid'"):
        collect_demos(
            "libero_10", [0], 1, out=tmp_path / "c", collect_cfg=CollectConfig(placements="grid"), **kwargs
        )
