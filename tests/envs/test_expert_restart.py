"""Scripted experts restarted mid-task (the oracle planner's ``continuation="restart"``): a fresh expert started at
a state of another expert's episode reads from the scene what is done and finishes the task from there."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from flip_rl.envs.experts import make_expert
from flip_rl.envs.experts.libero_10 import Skill, SkillSequenceExpert
from flip_rl.envs.experts.scene import Scene

SUITE = "libero_10"


def _episode(task_id: int, init_state: int, steps: int):
    """The expert's first ``steps`` steps from a fixed init state: (env, per-step snapshots, fixture poses)."""
    from flip_rl.envs.experts.rollout import libero_init_states, make_state_env, reset_to_init_state
    from flip_rl.envs.fixtures import fixture_poses
    from flip_rl.planners.oracle import snapshot

    env = make_state_env(SUITE, task_id)
    obs = reset_to_init_state(env, libero_init_states(SUITE, task_id)[init_state], seed=init_state)
    expert = make_expert(SUITE, task_id)
    expert.reset(env)
    snaps = []
    for _ in range(steps):
        snaps.append(snapshot(env))
        obs, _, _, _ = env.step(expert.act(obs))
    return env, snaps, fixture_poses(env.sim.model).copy()


def _restart(
    env, snap, fixture_pose, task_id: int, max_steps: int = 300, watch: str | None = None
) -> tuple[bool, Scene, bool]:
    """A fresh expert from ``snap`` in ``env``, run until success or its plan ends: (success, the scene,
    whether the hand ever held object ``watch``)."""
    from flip_rl.envs.fixtures import set_fixture_poses
    from flip_rl.planners.oracle import load_snapshot

    env.reset()
    set_fixture_poses(env.sim.model, fixture_pose)
    obs = load_snapshot(env, snap)
    env.env.timestep, env.env.done = 0, False
    expert = make_expert(SUITE, task_id)
    expert.reset(env)
    scene = Scene(env)
    touched = False
    for _ in range(max_steps):
        obs, _, _, _ = env.step(expert.act(obs))
        touched = touched or (watch is not None and scene.holds(watch))
        if env.check_success():
            return True, scene, touched
        if expert.finished:
            break
    return False, scene, touched


@pytest.fixture(scope="module")
def book_episode():
    """Task 5 from init state 1: approach by step 20, descending by 50, grasp closing by 70, carry by 110,
    above the caddy and lowering by 146."""
    env, snaps, fixture_pose = _episode(5, 1, 150)
    yield env, snaps, fixture_pose
    env.close()


@pytest.mark.parametrize("step", [20, 50, 70, 110, 135])
def test_an_expert_restarted_at_any_phase_of_a_pick_and_place_finishes_it(book_episode, step):
    env, snaps, fixture_pose = book_episode
    success, scene, _ = _restart(env, snaps[step], fixture_pose, 5)
    assert success and scene.goal_met("black_book_1")


def test_an_expert_restarted_above_the_placement_lowers_from_there(book_episode):
    """Not back up to the carry height first: a plan that climbs every time it restarts never arrives."""
    env, snaps, fixture_pose = book_episode
    from flip_rl.envs.fixtures import set_fixture_poses
    from flip_rl.planners.oracle import load_snapshot

    env.reset()
    set_fixture_poses(env.sim.model, fixture_pose)
    obs = load_snapshot(env, snaps[146])  # lowering the book into the caddy, 2 cm below the carry height
    env.env.timestep, env.env.done = 0, False
    expert, scene = make_expert(SUITE, 5), Scene(env)
    expert.reset(env)
    z0, heights = scene.eef_pos()[2], []
    for _ in range(20):
        obs, _, _, _ = env.step(expert.act(obs))
        heights.append(scene.eef_pos()[2])
    assert max(heights) < z0 + 0.015 and min(heights) < z0 - 0.01


def test_the_scene_tells_a_held_object_and_a_met_goal(book_episode):
    from flip_rl.envs.fixtures import set_fixture_poses
    from flip_rl.planners.oracle import load_snapshot

    env, snaps, fixture_pose = book_episode
    scene = Scene(env)
    env.reset()
    set_fixture_poses(env.sim.model, fixture_pose)
    load_snapshot(env, snaps[0])
    assert not scene.holds("black_book_1") and not scene.goal_met("black_book_1")
    load_snapshot(env, snaps[110])
    assert scene.holds("black_book_1") and not scene.goal_met("black_book_1")
    assert not scene.goal_met("white_yellow_mug_1")  # no goal names the mug: never met


def test_a_restarted_expert_leaves_a_placed_object_where_it_is():
    """Task 0: restarted once the first can lies in the basket, the expert goes for the second only."""
    env, snaps, fixture_pose = _episode(0, 1, 200)
    try:
        from flip_rl.envs.fixtures import set_fixture_poses
        from flip_rl.planners.oracle import load_snapshot

        scene = Scene(env)
        set_fixture_poses(env.sim.model, fixture_pose)
        placed_at = None
        for t, snap in enumerate(snaps):
            load_snapshot(env, snap)
            if scene.goal_met("alphabet_soup_1") and not scene.holds("alphabet_soup_1"):
                placed_at = t
                break
        assert placed_at is not None, "the expert had not placed the first can by step 200"
        success, scene, touched = _restart(
            env, snaps[placed_at], fixture_pose, 0, max_steps=350, watch="alphabet_soup_1"
        )
        assert success and not touched
    finally:
        env.close()


def test_a_skill_the_scene_shows_done_is_skipped():
    ran: list[str] = []

    def run(name):
        def skill(motion):
            ran.append(name)
            yield np.zeros(7)

        return skill

    expert = SkillSequenceExpert(
        "fake",
        [Skill(run("done"), done=lambda scene: True), Skill(run("todo"), done=lambda s: False), run("bare")],
    )
    expert.scene, expert.motion = SimpleNamespace(), SimpleNamespace(idle=lambda: np.ones(7))
    expert._plan = expert.plan()
    actions = [expert.act({}) for _ in range(3)]
    assert ran == ["todo", "bare"] and expert.finished
    assert np.array_equal(actions[-1], np.ones(7))  # idles once the plan is through
