"""Recovery demos: start states in the env, takeover selection, and the expert continuing from a policy's state."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from libero.libero.envs.env_wrapper import ControlEnv
from tensordict import TensorDict

from flip_rl.config import CollectConfig, EnvConfig
from flip_rl.data.schema import FIXTURE_POSE, SIM_STATE
from flip_rl.envs.libero import START_STATE_BASE, make_libero_env
from flip_rl.errors import InputError
from flip_rl.rollouts.demos import collect_task
from flip_rl.rollouts.recovery import first_lift_step, parse_ids, plan_takeovers, takeover_steps

from .stand_in_expert import DescendingExpert

TASK = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"


def test_takeover_steps_spread_before_the_lift():
    assert takeover_steps(100, 1, min_step=10) == [54]
    assert takeover_steps(100, 3, min_step=10) == [32, 54, 77]
    assert takeover_steps(11, 2, min_step=10) == [10]  # one step left: one takeover
    assert takeover_steps(10, 2, min_step=10) == []  # lifted before min_step: none
    with pytest.raises(InputError, match="per_episode"):
        takeover_steps(100, 0)


def test_parse_ids():
    assert parse_ids("0-3") == [0, 1, 2, 3]
    assert parse_ids("0,3,5-6") == [0, 3, 5, 6]
    with pytest.raises(InputError, match="--init-states"):
        parse_ids("a-b")


def _states_after_steps(n: int) -> tuple[np.ndarray, np.ndarray]:
    env = make_libero_env(
        "libero_10", 0, views=(), init_state_id=0, max_episode_steps=50, env_kwargs={"hard_reset": False}
    )
    try:
        rollout = env.rollout(n, break_when_any_done=False)
        return rollout[SIM_STATE].numpy(), rollout[FIXTURE_POSE].numpy()
    finally:
        env.close()


def test_a_registered_start_state_is_loaded_exactly():
    states, poses = _states_after_steps(6)
    env = make_libero_env(
        "libero_10", 0, views=(), settle_steps=0, max_episode_steps=5, env_kwargs={"hard_reset": False}
    )
    try:
        env.register_start_state(START_STATE_BASE + 7, states[5], poses[5])
        env.set_init_state_sequence([START_STATE_BASE + 7])
        td = env.reset()
        assert np.array_equal(td[SIM_STATE].numpy()[1:], states[5][1:])  # all but the sim time
        assert np.allclose(td[FIXTURE_POSE].numpy(), poses[5])
        assert int(td["init_state_id"]) == START_STATE_BASE + 7
        with pytest.raises(InputError, match="START_STATE_BASE"):
            env.register_start_state(3, states[5])
        with pytest.raises(InputError, match="flattened MuJoCo state"):
            env.register_start_state(START_STATE_BASE, states[5][:-1])
        with pytest.raises(InputError, match="fixture_pose"):
            env.register_start_state(START_STATE_BASE, states[5], poses[5][:1])
        with pytest.raises(InputError, match="invalid"):
            env.set_init_state_sequence([START_STATE_BASE + 8])  # never registered
    finally:
        env.close()


def test_first_lift_step_finds_the_first_raised_object():
    states, _ = _states_after_steps(6)
    assert first_lift_step("libero_10", 0, states) == len(states)  # nothing lifted in 6 steps
    lifted = _raise_first_object(states, from_step=3)
    assert first_lift_step("libero_10", 0, lifted) == 3
    assert first_lift_step("libero_10", 0, lifted, tolerance=0.1) == len(states)


def test_takeovers_spread_before_the_lift_or_over_the_whole_episode():
    states, poses = _states_after_steps(40)
    traj = TensorDict(
        {SIM_STATE: torch.as_tensor(states), FIXTURE_POSE: torch.as_tensor(poses)}, batch_size=[len(states)]
    )
    before = plan_takeovers("libero_10", 0, {3: traj}, per_episode=2, min_step=10)
    whole = plan_takeovers("libero_10", 0, {3: traj}, per_episode=2, min_step=10, window="whole_episode")
    assert [p["takeover_step"] for p in before] == takeover_steps(len(states), 2, 10)  # nothing lifted
    assert [p["takeover_step"] for p in whole] == takeover_steps(len(states), 2, 10)
    lifted = _raise_first_object(states, from_step=20)
    traj.set(SIM_STATE, torch.as_tensor(lifted))
    before = plan_takeovers("libero_10", 0, {3: traj}, per_episode=2, min_step=10)
    whole = plan_takeovers("libero_10", 0, {3: traj}, per_episode=2, min_step=10, window="whole_episode")
    assert max(p["takeover_step"] for p in before) < 20 <= max(p["takeover_step"] for p in whole)
    assert whole[0]["state"] == lifted[whole[0]["takeover_step"]].tolist() and whole[0]["takeover_of"] == 3
    with pytest.raises(InputError, match="takeover window 'carry'"):
        plan_takeovers("libero_10", 0, {3: traj}, per_episode=2, window="carry")


def _raise_first_object(states: np.ndarray, from_step: int, dz: float = 0.05) -> np.ndarray:
    """``states`` with task 0's first object raised ``dz`` m from ``from_step`` on."""
    from flip_rl.envs.experts.rollout import make_state_env
    from flip_rl.envs.experts.scene import Scene

    env = make_state_env("libero_10", 0)
    env.reset()
    scene = Scene(env)
    body = scene.body_id(scene.objects()[0])
    qpos_z = int(env.sim.model.jnt_qposadr[env.sim.model.body_jntadr[body]]) + 2  # free joint: x, y, z
    env.close()
    lifted = states.copy()
    lifted[from_step:, 1 + qpos_z] += dz  # the flattened state is [time, qpos, qvel]
    return lifted


class StepExpert(DescendingExpert):
    """Moves the arm down; done after 5 steps."""

    steps_to_finish = 5


def test_the_expert_continues_from_each_start_state(tmp_path, monkeypatch):
    monkeypatch.setattr(
        ControlEnv, "check_success", lambda self: True
    )  # every episode ends at its first step
    states, poses = _states_after_steps(8)
    starts = {START_STATE_BASE + k: (states[t], poses[t]) for k, t in enumerate((3, 7))}
    summary = collect_task(
        "libero_10",
        0,
        2,
        tmp_path,
        image_size=16,
        views=("agentview",),
        env_cfg=EnvConfig(settle_steps=5),  # a start state gets none
        collect_cfg=CollectConfig(max_steps=10, frames_per_batch=4),
        expert_factory=lambda suite, task_id: StepExpert("x"),
        env_kwargs={"hard_reset": False},
        progress=False,
        start_states=starts,
    )
    assert summary["added"] == 2
    with h5py.File(tmp_path / f"{TASK}_demo.hdf5") as f:
        demos = [f[f"data/{d}"] for d in sorted(f["data"])]
        assert [int(d.attrs["init_state_id"]) for d in demos] == sorted(starts)
        for d in demos:
            state, _ = starts[int(d.attrs["init_state_id"])]
            assert np.array_equal(d["states"][0][1:], state[1:])  # recorded from the start state itself
