"""The privileged planner on a real LIBERO task (libero_10 task 5, a pick-and-place with a working expert), 32 px.

One scripted demo is recorded once (the real env steps with its own expert's actions while the planner's
recorder watches); the oracle's plan at a demo state must then be that demo's own future: the sim-tracker
annotation of its next L frames and its rendered frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flip_rl.config import PolicyConfig
from flip_rl.data.schema import (
    ACTION,
    FLOW_POINTS,
    FLOW_VISIBLE,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE_EMBEDDING,
    PLAN_FLOW,
    PLAN_VIDEO,
    QUERY_POINTS,
    grid_points,
)
from flip_rl.errors import InputError
from flip_rl.planners.oracle import EpisodeRecord, OraclePlanner, OracleRecorder, snapshot

SUITE, TASK, SIZE, GRID, L = "libero_10", 5, 32, 8, 8
VIEWS = ("agentview", "robot0_eye_in_hand")
DEMO_STEPS = 72  # the expert has grasped the book and lifts it by ~step 60


@dataclass
class Demo:
    env: object
    planner: OraclePlanner
    states: np.ndarray  # (T+1)×S, reset first
    pixels: torch.Tensor  # (T+1)×V×3×H×W uint8
    fixture_pose: np.ndarray
    record: EpisodeRecord  # the recorder's, of the whole demo


def _query(n: int = 1) -> TensorDict:
    grid = grid_points(GRID, SIZE, SIZE)[None].expand(len(VIEWS), -1, -1)
    return TensorDict({QUERY_POINTS: grid[None].expand(n, -1, -1, -1).clone()}, batch_size=[n])


def _at(demo: Demo, t: int) -> EpisodeRecord:
    """The planner's record as it stood at demo step t."""
    return EpisodeRecord(demo.record.fixture_pose, demo.record.steps[: t + 1])


@pytest.fixture(scope="module")
def demo():
    from flip_rl.envs.experts import make_expert
    from flip_rl.envs.libero import make_libero_env

    env = make_libero_env(
        SUITE, TASK, image_size=SIZE, views=VIEWS, init_state_id=0, expert=make_expert(SUITE, TASK)
    )
    planner = OraclePlanner(SUITE, TASK, image_size=SIZE, views=VIEWS, horizon=L)
    planner.attach(env)
    recorder = OracleRecorder(planner)
    td = recorder._reset(None, env.reset())
    states, pixels = [td["obs", "sim_state"].numpy()], [td["obs", "pixels"]]
    for _ in range(DEMO_STEPS):
        td = env.step(td.set(ACTION, td["expert_action"]))["next"]
        recorder._step(None, td)
        states.append(td["obs", "sim_state"].numpy())
        pixels.append(td["obs", "pixels"])
    fixture_pose = td["obs", "fixture_pose"].numpy()
    yield Demo(env, planner, np.stack(states), torch.stack(pixels), fixture_pose, planner.record)
    planner.close()
    env.close()


def test_the_plan_has_the_shapes_the_plan_conditioned_policy_reads(demo):
    from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims

    demo.planner.record = _at(demo, 30)
    td = demo.planner(_query())
    flow, video = td[PLAN_FLOW], td[PLAN_VIDEO]
    assert flow.shape == (1, len(VIEWS), L, GRID * GRID, 2) and flow.dtype == torch.float32
    assert video.shape == (1, L, len(VIEWS), 3, SIZE, SIZE) and video.dtype == torch.uint8
    assert td[FLOW_VISIBLE].shape == (1, len(VIEWS), L, GRID * GRID) and td[FLOW_VISIBLE].dtype == torch.bool
    assert torch.equal(flow[0, :, 0], td[QUERY_POINTS][0])  # points[:, 0] is the grid, as in the store
    dims = PolicyDims(
        history=2,
        views=2,
        image_size=SIZE,
        proprio_dim=15,
        embedding_dim=8,
        plan_horizon=L,
        num_points=GRID**2,
    )
    cfg = PolicyConfig(
        variant="fv", hidden=16, depth=1, heads=2, inference_steps=2, image_patch=8, image_tokens=1
    )
    acting = PlanConditionedDiffusionPolicy(cfg, dims).for_planner()
    td.update(
        {
            HISTORY_PIXELS: demo.pixels[29:31][None],
            HISTORY_PROPRIO: torch.zeros(1, 2, 15),
            LANGUAGE_EMBEDDING: torch.zeros(1, 8),
        }
    )
    acting(td)
    assert td[ACTION].shape == (1, dims.action_horizon, 7)


@pytest.fixture(scope="module")
def annotation(demo):
    """The sim-tracker annotation of the whole demo (as the store's demos are annotated)."""
    from flip_rl.annotate.sim_tracker import SimTracker
    from flip_rl.envs.replay import StateRenderer

    renderer = StateRenderer(SUITE, TASK, image_size=SIZE, views=VIEWS, depth=True, segmentation=True)
    try:
        renderer.set_fixture_poses(demo.fixture_pose)
        return SimTracker(renderer).track(None, grid=GRID, horizon=L, states=demo.states)
    finally:
        renderer.close()


@pytest.fixture
def continued(demo, request):
    """The demo's planner with ``continuation`` = the test's parameter (restored after)."""
    saved = demo.planner.continuation
    demo.planner.continuation = request.param
    yield demo.planner
    demo.planner.continuation = saved


@pytest.mark.parametrize(
    ("continued", "t"),
    [("lockstep", 0), ("lockstep", 30), ("lockstep", 60), ("restart", 0)],
    indirect=["continued"],
)
def test_the_oracle_plan_at_a_demo_state_is_that_demos_future(demo, annotation, continued, t):
    """The lockstep expert is the demo's own at every step; a restarted one is at the demo's first state."""
    rollout = continued.rollout(_at(demo, t))
    np.testing.assert_array_equal(rollout, demo.states[t : t + L + 1])
    plan = continued.plan(_at(demo, t), grid_points(GRID, SIZE, SIZE).double().numpy())
    assert torch.equal(plan[PLAN_VIDEO], demo.pixels[t + 1 : t + 1 + L])  # the env's own frames
    torch.testing.assert_close(plan[PLAN_FLOW], annotation[FLOW_POINTS][t], atol=1e-3, rtol=0)
    assert torch.equal(plan[FLOW_VISIBLE], annotation[FLOW_VISIBLE][t])


def _eef_and_book(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End-effector and book positions (T×3 each, m) along flattened states T×S of task 5."""
    from flip_rl.envs.experts.rollout import make_state_env
    from flip_rl.envs.experts.scene import Scene

    env = make_state_env(SUITE, TASK)
    try:
        env.reset()
        scene, eef, book = Scene(env), [], []
        for state in states:
            env.sim.set_state_from_flattened(state)
            env.sim.forward()
            eef.append(scene.eef_pos())
            book.append(scene.pos("black_book_1"))
        return np.stack(eef), np.stack(book)
    finally:
        env.close()


@pytest.mark.parametrize("continued", ["restart"], indirect=True)
def test_a_restarted_expert_plans_the_tracks_of_its_own_continuation_close_to_the_demos(demo, continued):
    t = 10  # the hand on its way to the book
    rollout = continued.rollout(_at(demo, t))
    np.testing.assert_array_equal(rollout[0], demo.states[t])
    eef, _ = _eef_and_book(rollout)
    demo_eef, _ = _eef_and_book(demo.states[t : t + L + 1])
    assert np.linalg.norm(eef[-1] - eef[0]) > 0.01  # it moves on
    assert np.abs(eef - demo_eef).max() < 0.02  # along the demo's path
    plan = continued.plan(_at(demo, t), grid_points(GRID, SIZE, SIZE).double().numpy())
    again = continued.plan(_at(demo, t), grid_points(GRID, SIZE, SIZE).double().numpy())
    for key in (PLAN_FLOW, PLAN_VIDEO, FLOW_VISIBLE):
        assert torch.equal(plan[key], again[key])


@pytest.mark.parametrize("continued", ["restart"], indirect=True)
def test_a_restarted_expert_carries_on_with_the_book_in_the_hand(demo, continued):
    """At the demo's last step the book is grasped and rising: the plan lifts it on, it does not let go."""
    rollout = continued.rollout(_at(demo, DEMO_STEPS))
    eef, book = _eef_and_book(rollout)
    assert book[-1, 2] > book[0, 2] + 0.01  # lifted on
    np.testing.assert_allclose(book - book[0], eef - eef[0], atol=0.01)  # moving with the hand


def test_an_unknown_continuation_is_refused():
    with pytest.raises(InputError, match="continuation='replay'.*restart.*lockstep"):
        OraclePlanner(image_size=SIZE, views=VIEWS, horizon=L, continuation="replay")


def test_planning_leaves_the_real_env_as_it_was(demo):
    import mujoco

    demo.planner.record = _at(demo, DEMO_STEPS)
    sim = demo.env.sim
    model, data = sim.model._model, sim.data._data
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION)
    before, after = np.empty(size), np.empty(size)
    mujoco.mj_getState(model, data, before, mujoco.mjtState.mjSTATE_INTEGRATION)
    snap = snapshot(demo.env.raw_env)
    demo.planner(_query())
    mujoco.mj_getState(model, data, after, mujoco.mjtState.mjSTATE_INTEGRATION)
    assert before.tobytes() == after.tobytes()
    again = snapshot(demo.env.raw_env)
    assert snap.state.tobytes() == again.state.tobytes() and snap.gripper.tobytes() == again.gripper.tobytes()


def test_the_same_state_gives_the_same_plan(demo):
    demo.planner.record = _at(demo, 45)
    first, second = demo.planner(_query()), demo.planner(_query())
    for key in (PLAN_FLOW, PLAN_VIDEO, FLOW_VISIBLE):
        assert torch.equal(first[key], second[key])


def test_a_finished_expert_pads_the_plan_with_its_last_state(demo):
    class Finished:
        finished = True

        def reset(self, env):
            pass

        def act(self, obs):
            return np.zeros(7)

    planner = demo.planner
    planner.expert_factory, saved = (lambda suite, task_id: Finished()), planner.expert_factory
    try:
        plan = planner.plan(_at(demo, 20), grid_points(GRID, SIZE, SIZE).double().numpy())
    finally:
        planner.expert_factory = saved
    assert torch.equal(plan[PLAN_VIDEO], demo.pixels[20][None].expand(L, -1, -1, -1, -1))
    torch.testing.assert_close(
        plan[PLAN_FLOW], plan[PLAN_FLOW][:, :1].expand(-1, L, -1, -1), atol=1e-3, rtol=0
    )


def test_the_oracle_plans_for_one_env_only(demo):
    demo.planner.record = _at(demo, 10)
    with pytest.raises(InputError, match="eval.workers=1"):
        demo.planner(_query(2))


def test_plans_stay_exact_across_the_real_envs_next_reset(demo):
    """LIBERO's reset rebuilds the real env's simulator and render context (the planner's renderers survive)."""
    recorder = OracleRecorder(demo.planner)
    demo.env.set_init_state_id(1)
    td = recorder._reset(None, demo.env.reset())
    plan = demo.planner(_query())
    pixels = []
    for _ in range(L):
        td = demo.env.step(td.set(ACTION, td["expert_action"]))["next"]
        recorder._step(None, td)
        pixels.append(td["obs", "pixels"])
    assert len(demo.planner.record.steps) == L + 1  # a new episode's record
    assert torch.equal(plan[PLAN_VIDEO][0], torch.stack(pixels))
