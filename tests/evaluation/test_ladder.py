"""flip_rl.evaluation.ladder: the row registry, each row's config and init states, bad input, and a ladder
that resumes episode by episode after an interruption (fake envs, agent and store; one LIBERO expert episode)."""

from __future__ import annotations

import json

import pytest
import torch
from agents.agent_fakes import _agent

from flip_rl.config import FlipConfig
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.experts.plan_expert import PlanExpert
from flip_rl.envs.libero import RANDOM_PLACEMENT_BASE
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import EPISODES_FILE, read_episode_log
from flip_rl.evaluation.expert_eval import evaluate_expert
from flip_rl.evaluation.ladder import (
    LADDER_ROWS,
    check_oracle_tasks,
    evaluate_row,
    get_row,
    ordered_rows,
    row_config,
    row_init_state_ids,
    row_variants,
    run_ladder,
    train_init_state_ids,
)

from .ladder_fakes import Crash, FakeStore, expert_env_factory, policy_env_factory

torch.set_num_threads(1)
R = RANDOM_PLACEMENT_BASE


def _cfg(offset: int = 40) -> FlipConfig:
    cfg = FlipConfig()
    cfg.env.suite, cfg.env.tasks = "fake", [0, 1]
    cfg.eval.init_state_offset = offset
    cfg.eval.video = False
    cfg.policy.acting_threads = 0
    return cfg


def _fifty(task_id: int) -> int:
    return 50


# -- registry and configs ------------------------------------------------------------------------------
def test_rows_are_registered_in_the_ladders_order():
    assert list(LADDER_ROWS) == [
        "expert",
        "oracle_f",
        "oracle_v",
        "oracle_fv",
        "flip_f",
        "flip_v",
        "flip_fv",
        "flip_nv_fv",
        "dp",
        "train_state_dp",
    ]
    planners = {name: (r.variant, r.planner, r.use_value, r.init_states) for name, r in LADDER_ROWS.items()}
    assert planners["expert"] == (None, "none", True, "eval")
    assert planners["oracle_v"] == ("v", "oracle", True, "eval")
    assert planners["flip_f"] == ("f", "world_model", True, "eval")
    assert planners["flip_nv_fv"] == ("fv", "world_model", False, "eval")
    assert planners["train_state_dp"] == ("dp", "none", True, "train")
    assert all(r.acts and r.isolates for r in LADDER_ROWS.values())
    rows = ordered_rows(FlipConfig().ladder.rows)  # the default rows, in the ladder's order
    assert [r.name for r in rows] == ["expert", "oracle_fv", "flip_fv", "flip_nv_fv", "dp", "train_state_dp"]
    assert row_variants(rows) == ["fv", "dp"]


def test_an_unknown_row_is_refused_with_the_known_ones():
    with pytest.raises(InputError, match="unknown ladder row 'flip_x'") as e:
        get_row("flip_x")
    assert "\n" not in str(e.value) and all(name in str(e.value) for name in LADDER_ROWS)
    with pytest.raises(InputError, match="'nope'"):
        ordered_rows(["dp", "nope"])


def test_row_config_sets_planner_value_and_variant_on_a_copy():
    cfg = FlipConfig()
    cfg.eval.workers = 3
    oracle = row_config(cfg, get_row("oracle_f"))
    assert (oracle.eval.planner, oracle.eval.workers, oracle.policy.variant) == ("oracle", 1, "f")
    nv = row_config(cfg, get_row("flip_nv_fv"))
    assert (nv.eval.planner, nv.planner.use_value, nv.policy.variant, nv.eval.workers) == (
        "world_model",
        False,
        "fv",
        3,
    )
    assert row_config(cfg, get_row("flip_v")).planner.use_value is True
    assert row_config(cfg, get_row("dp")).policy.variant == "dp"
    cfg.planner.use_value = False
    assert row_config(cfg, get_row("flip_fv")).planner.use_value is True
    assert row_config(cfg, get_row("train_state_dp")).eval.allow_train_states is True
    assert row_config(cfg, get_row("dp")).eval.allow_train_states is False
    assert (cfg.eval.planner, cfg.eval.workers, cfg.policy.variant) == ("world_model", 3, "fv")  # untouched


# -- init states -----------------------------------------------------------------------------------
def test_train_rows_start_from_the_training_demos_init_states(tmp_path):
    store = FakeStore(
        tmp_path / "demos.hdf5",
        [
            ("fake", 0, 3, "val"),  # held out: not a training demo
            ("fake", 0, 7, "train"),
            ("fake", 1, R + 5, "train"),  # a random placement
            ("fake", 0, 1, "train"),
            ("fake", 2, 9, "train"),  # a task the ladder does not evaluate
            ("fake", 0, 7, "train"),  # a second demo from the same state: one episode
            ("other", 0, 11, "train"),
        ],
    )
    assert train_init_state_ids(store, "fake", [0, 1]) == {0: [7, 1], 1: [R + 5]}


def test_train_rows_with_few_labelled_demos_start_from_those_demos_only(tmp_path):
    """policy.labelled_episodes_per_task = N: the policy trained on the actions of the first N training demos
    of each task (by episode id), so train-state dp starts from theirs, not from the other demos'."""
    store = FakeStore(
        tmp_path / "demos.hdf5",
        [("fake", 0, R + 3, "train"), ("fake", 0, R + 1, "train"), ("fake", 0, R + 2, "train")],
    )
    assert train_init_state_ids(store, "fake", [0], labelled_per_task=2) == {0: [R + 3, R + 1]}
    cfg = _cfg()
    cfg.env.tasks, cfg.policy.labelled_episodes_per_task = [0], 1
    assert row_init_state_ids(cfg, get_row("train_state_dp"), store) == {0: [R + 3]}
    with pytest.raises(InputError, match="has 3 action-labelled"):
        train_init_state_ids(store, "fake", [0], labelled_per_task=4)


def test_the_train_row_runs_those_states_and_refuses_more_episodes_than_it_has(tmp_path):
    store = FakeStore(tmp_path / "d.hdf5", [("fake", 0, 7, "train"), ("fake", 0, R + 2, "train")])
    cfg = _cfg()
    cfg.env.tasks = [0]
    ckpt = tmp_path / "run" / "policy_dp" / "ckpt"
    ckpt.mkdir(parents=True)
    (ckpt / "latest").write_text("step_1")
    agent, _ = _agent("dp")
    started: list = []
    kw = {"agent": agent, "make_env": policy_env_factory(started), "num_init_states": _fifty, "store": store}
    with pytest.raises(
        InputError, match="started from 2 init states; set ladder.episodes_per_task <= 2"
    ) as e:
        evaluate_row(cfg, "train_state_dp", tmp_path / "run", tmp_path / "out", episodes=3, **kw)
    assert "\n" not in str(e.value) and started == []
    result = evaluate_row(cfg, "train_state_dp", tmp_path / "run", tmp_path / "out", episodes=2, **kw)
    assert started == [(0, 7), (0, R + 2)]
    assert [r["init_state"] for r in result["per_episode"]["fake/0"]] == [7, R + 2]
    header, _ = read_episode_log(tmp_path / "out" / EPISODES_FILE)
    assert header["setting"]["init_state_ids"] == {"0": [7, R + 2]}
    assert header["setting"]["init_state_offset"] is None


def test_more_episodes_than_init_states_is_refused():
    with pytest.raises(InputError, match="need init states 40-59, but fake/0 has 50") as e:
        evaluate_row(_cfg(offset=40), "expert", "run", "out", episodes=20, num_init_states=_fifty)
    assert "\n" not in str(e.value)
    with pytest.raises(InputError, match=r"init state ids \[50\] are neither"):
        evaluate_expert(_cfg(), "out", init_state_ids={0: [1, 50], 1: [R]}, num_init_states=_fifty)


def test_a_missing_policy_checkpoint_names_the_path_and_the_row(tmp_path):
    with pytest.raises(InputError, match="ladder row 'flip_v'") as e:
        evaluate_row(_cfg(), "flip_v", tmp_path, tmp_path / "out", episodes=1, num_init_states=_fifty)
    assert str(tmp_path / "policy_v" / "ckpt") in str(e.value) and "\n" not in str(e.value)


class _Replayable(PlanExpert):
    def plan(self):
        yield from ()


class _Opaque(ScriptedExpert):
    def act(self, obs):
        return torch.zeros(7).numpy()


def test_oracle_rows_need_an_expert_that_restarts_mid_episode():
    check_oracle_tasks("fake", [0, 1], lambda suite, t: _Replayable("t"))  # PlanExperts pass
    with pytest.raises(InputError, match="fake/1: its expert _Opaque is no PlanExpert") as e:
        check_oracle_tasks("fake", [0, 1], lambda suite, t: _Replayable("t") if t == 0 else _Opaque("t"))
    assert "\n" not in str(e.value)

    def none_for_task_3(suite, t):
        raise NotImplementedError(f"no scripted expert for libero_10 task {t} yet")

    with pytest.raises(InputError, match="oracle plans for fake/3 need its scripted expert: no scripted"):
        check_oracle_tasks("fake", [3], none_for_task_3)


def test_an_oracle_row_checks_the_experts_before_it_runs(tmp_path):
    ckpt = tmp_path / "policy_fv" / "ckpt"
    ckpt.mkdir(parents=True)
    (ckpt / "latest").write_text("step_1")
    with pytest.raises(InputError, match="no PlanExpert"):
        evaluate_row(
            _cfg(),
            "oracle_fv",
            tmp_path,
            tmp_path / "out",
            episodes=1,
            expert_factory=lambda s, t: _Opaque("t"),
        )


# -- the expert row and resume ---------------------------------------------------------------------
def test_the_expert_row_acts_with_the_experts_actions_and_resumes(tmp_path):
    out, started, actions = tmp_path / "expert", [], []
    kw = {"episodes": 4, "num_init_states": _fifty}
    with pytest.raises(Crash):  # task 1 dies in its second episode (init state 41)
        evaluate_expert(_cfg(), out, make_env=expert_env_factory(started, actions, {1: (1, 2)}), **kw)
    assert actions[:4] == pytest.approx([0.0, 0.1, 0.2, 0.0])  # the in-env expert's t / 10, executed
    header, done = read_episode_log(out / EPISODES_FILE)
    assert header["setting"]["actor"] == "scripted expert" and header["setting"]["init_state_offset"] == 40
    assert [(r["task"], r["init_state"]) for r in done] == [("fake/0", i) for i in range(40, 44)] + [
        ("fake/1", 40)
    ]
    r0 = done[0]
    assert (r0["success"], r0["length"], r0["planning_seconds"]) == (True, 3, 0.0)
    assert (done[1]["success"], done[1]["length"]) == (False, 6)
    assert {"seconds", "control_seconds", "env_seconds"} <= set(r0)

    started.clear()
    result = evaluate_expert(_cfg(), out, make_env=expert_env_factory(started, []), **kw)
    assert started == [(1, 41), (1, 42), (1, 43)]  # only the episodes not in the log
    assert result["resumed"] == 5 and result["episodes"] == 8 and result["successes"] == 4
    _, every = read_episode_log(out / EPISODES_FILE)
    assert sorted((r["task"], r["init_state"]) for r in every) == sorted(
        (t, i) for t in ("fake/0", "fake/1") for i in range(40, 44)
    )
    with pytest.raises(InputError, match="max_episode_steps: the file has 400, now 300"):
        cfg = _cfg()
        cfg.eval.max_episode_steps = 300
        evaluate_expert(cfg, out, make_env=expert_env_factory(started, []), **kw)


def test_an_interrupted_ladder_resumes_without_running_an_episode_twice(tmp_path):
    run_dir, started, policy_started = tmp_path / "run", [], []
    ckpt = run_dir / "policy_dp" / "ckpt"
    ckpt.mkdir(parents=True)
    (ckpt / "latest").write_text("step_1")
    store = FakeStore(tmp_path / "d.hdf5", [("fake", t, i, "train") for t in (0, 1) for i in (0, 1, R + 9)])
    agent, _ = _agent("dp")
    cfg = _cfg()
    cfg.ladder.rows = ["train_state_dp", "dp", "expert"]

    def kwargs(crash=None):
        return {
            "expert": {"make_env": expert_env_factory(started, []), "num_init_states": _fifty},
            "dp": {
                "agent": agent,
                "make_env": policy_env_factory(policy_started, crash),
                "num_init_states": _fifty,
            },
            "train_state_dp": {
                "agent": agent,
                "make_env": policy_env_factory(policy_started),
                "num_init_states": _fifty,
                "store": store,
            },
        }

    with pytest.raises(Crash):  # the dp row dies in task 1's third episode
        run_ladder(cfg, run_dir, episodes=3, row_kwargs=kwargs(crash={1: (2, 1)}))
    assert len(started) == 6  # the expert row (first in the ladder's order) finished
    assert (run_dir / "ladder" / "expert" / "row.json").exists()
    assert not (run_dir / "ladder" / "dp" / "row.json").exists()
    first = list(policy_started)

    started.clear()
    policy_started.clear()
    result = run_ladder(cfg, run_dir, episodes=3, row_kwargs=kwargs())
    assert started == [] and result["skipped"] == ["expert"]  # finished: not run again
    assert policy_started[0] == (1, 42)  # dp: only its missing episode, then the train-state row
    assert policy_started[1:] == [(t, i) for t in (0, 1) for i in (0, 1, R + 9)]
    assert sorted(first[:-1] + policy_started[:1]) == sorted((t, i) for t in (0, 1) for i in (40, 41, 42))
    assert result["evaluated"] == ["dp", "train_state_dp"]
    for name in ("expert", "dp", "train_state_dp"):
        _, episodes = read_episode_log(run_dir / "ladder" / name / EPISODES_FILE)
        keys = [(r["task"], r["init_state"]) for r in episodes]
        assert len(keys) == len(set(keys)) == 6, name  # none twice, none lost
    summary = json.loads((run_dir / "ladder" / "ladder.json").read_text())
    assert [r["name"] for r in summary["rows"]] == ["expert", "dp", "train_state_dp"]
    assert [r["successes"] for r in summary["rows"]] == [4, 4, 2]  # even init states succeed
    text = (run_dir / "ladder" / "ladder.md").read_text()
    assert text.splitlines()[2].startswith("| expert | 2/3 = 67 %")
    assert summary["policies"] == {"dp": {"checkpoint": "step_1", "labelled_episodes_per_task": 0}}
    assert "`dp` policy: step_1, trained on the actions of all training demos per task" in text
    again = run_ladder(cfg, run_dir, episodes=3, row_kwargs=kwargs())
    assert again["skipped"] == ["expert", "dp", "train_state_dp"] and started == []


def test_no_rows_is_refused(tmp_path):
    cfg = _cfg()
    cfg.ladder.rows = []
    with pytest.raises(InputError, match="ladder.rows is empty"):
        run_ladder(cfg, tmp_path)


# -- on LIBERO ---------------------------------------------------------------------------------------
def test_the_expert_row_on_libero_for_one_short_episode(tmp_path):
    cfg = FlipConfig()
    cfg.env.tasks = [0]
    cfg.eval.init_state_offset, cfg.eval.max_episode_steps = 0, 12
    result = evaluate_expert(cfg, tmp_path, episodes=1)
    (episode,) = result["per_episode"]["libero_10/0"]
    assert (episode["init_state"], episode["success"], episode["length"]) == (0, False, 12)
    assert 0 < episode["control_seconds"] < episode["seconds"]  # the expert's own time is measured
    _, logged = read_episode_log(tmp_path / EPISODES_FILE)
    assert [(r["task"], r["init_state"], r["length"]) for r in logged] == [("libero_10/0", 0, 12)]


def test_a_missing_checkpoint_is_refused_before_any_row_runs(tmp_path):
    cfg, started = _cfg(), []
    cfg.ladder.rows = ["expert", "flip_fv"]
    kwargs = {"expert": {"make_env": expert_env_factory(started, []), "num_init_states": _fifty}}
    with pytest.raises(InputError, match="ladder row 'flip_fv': no policy checkpoint at"):
        run_ladder(cfg, tmp_path, episodes=1, row_kwargs=kwargs)
    assert started == []


def test_a_finished_row_asked_with_other_settings_runs_again(tmp_path):
    cfg, started = _cfg(), []
    cfg.ladder.rows = ["expert"]
    kwargs = {"expert": {"make_env": expert_env_factory(started, []), "num_init_states": _fifty}}
    run_ladder(cfg, tmp_path, episodes=1, row_kwargs=kwargs)
    assert run_ladder(cfg, tmp_path, episodes=1, row_kwargs=kwargs)["skipped"] == ["expert"]
    assert run_ladder(cfg, tmp_path, episodes=2, row_kwargs=kwargs)["evaluated"] == ["expert"]
    assert started == [(0, 40), (1, 40), (0, 41), (1, 41)]  # the second request ran only its new episodes
    cfg.eval.video = True  # no outcome depends on it
    assert run_ladder(cfg, tmp_path, episodes=2, row_kwargs=kwargs)["skipped"] == ["expert"]
