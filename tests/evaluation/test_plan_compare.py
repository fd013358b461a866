"""eval.compare_oracle (flip_rl.evaluation.plan_compare): the oracle plans beside the world model without acting.

Fakes throughout: the stub world-model planner, a fake oracle whose plans differ from it by a known amount
(tests/evaluation/oracle_fakes.py), counting envs. Checked: the plan errors against hand-computed cases, the
three-panel video frames, the per-episode and pooled records and the ladder's column, that the outcomes are the
same with the option on and off, resuming with it toggled, and the bad inputs."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from agents.agent_fakes import CountingEnv, _agent
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.agents.agent import REPLANNED
from flip_rl.config import FlipConfig
from flip_rl.data.schema import PIXELS
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import (
    EPISODES_FILE,
    check_compare_oracle,
    episode_frames,
    evaluate_closed_loop,
    read_episode_log,
)
from flip_rl.evaluation.ladder import evaluate_row, run_ladder
from flip_rl.evaluation.plan_compare import OracleComparison, plan_errors, pool_plan_errors
from flip_rl.viz.media import frame_to_hwc
from flip_rl.viz.plan_video import draw_tracks

from .ladder_fakes import Crash, policy_env_factory
from .oracle_fakes import (
    ADE_MOVING_PX,
    ADE_PX,
    FRAME_OFFSET,
    PSNR_DB,
    ActionLogEnv,
    FakeOracle,
    Opaque,
)

torch.set_num_threads(1)


def _cfg(compare: bool = True) -> FlipConfig:
    cfg = FlipConfig()
    cfg.env.suite, cfg.env.tasks = "fake", [0, 1]
    cfg.eval.init_state_offset = 40
    cfg.eval.video = False
    cfg.eval.compare_oracle = compare
    cfg.policy.acting_threads = 0
    return cfg


def _fifty(task_id: int) -> int:
    return 50


def _run_dir(tmp_path, *variants: str):
    run_dir = tmp_path / "run"
    for variant in variants:
        ckpt = run_dir / f"policy_{variant}" / "ckpt"
        ckpt.mkdir(parents=True)
        (ckpt / "latest").write_text("step_1")
    return run_dir


def _noisy_fv_agent():
    """The tiny fv agent with random weights everywhere: its actions depend on the DDIM noise it draws."""
    agent, _ = _agent("fv")
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in agent.policy.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    return agent


# -- the plan errors -----------------------------------------------------------------------------------
def _plan(views=2, length=3, k=4, size=8, value=100):
    flow = torch.rand(views, length, k, 2) * size
    video = torch.full((length, views, 3, size, size), value, dtype=torch.uint8)
    return flow, video


def test_identical_plans_have_no_error_and_the_capped_psnr():
    flow, video = _plan()
    flow[:, 1:] += torch.tensor([2.0, 0.0])  # the oracle moves every point 2 px at step 1
    errors = plan_errors(flow, video, flow.clone(), video.clone())
    assert errors == {"ade_px": 0.0, "ade_moving_px": 0.0, "psnr_db": pytest.approx(100.0)}  # PSNR's cap


def test_a_known_offset_gives_that_ade_and_psnr():
    oracle_flow, oracle_video = _plan(value=100)
    oracle_flow[:, 1:] = oracle_flow[:, :1]  # the oracle moves nothing
    flow = oracle_flow.clone()
    flow[:, 1:] += torch.tensor([3.0, 4.0])  # the plan is 5 px off at every step after the first
    video = oracle_video.clone() - 51  # 0.2 off on every [0, 1] pixel
    errors = plan_errors(flow, video, oracle_flow, oracle_video)
    assert errors["ade_px"] == pytest.approx(5.0)
    assert errors["ade_moving_px"] is None  # no moving pair to average
    assert errors["psnr_db"] == pytest.approx(PSNR_DB, abs=1e-4)
    assert plan_errors(flow, None, oracle_flow, oracle_video)["psnr_db"] is None


def test_moving_pairs_are_those_the_oracle_moves_a_pixel_or_more():
    query = torch.tensor([[[4.0, 4.0], [12.0, 4.0], [4.0, 12.0], [12.0, 12.0]]])  # 1 view, K = 4
    plan = query[:, None].repeat(1, 3, 1, 1)
    oracle = plan.clone()
    oracle[:, 1:, 0::2] += torch.tensor([3.0, 4.0])
    oracle[:, 1:, 1::2] += torch.tensor([0.3, 0.4])
    video = torch.zeros(3, 1, 3, 8, 8, dtype=torch.uint8)
    errors = plan_errors(plan, video, oracle, video)
    assert errors["ade_px"] == pytest.approx(ADE_PX) and errors["ade_moving_px"] == pytest.approx(
        ADE_MOVING_PX
    )


def test_pooling_averages_over_the_planning_calls_of_the_compared_episodes():
    episodes = [
        {"plan_vs_oracle": {"calls": [{"ade_px": 1.0, "ade_moving_px": None, "psnr_db": 20.0}]}},
        {"plan_vs_oracle": {"calls": [{"ade_px": 2.0, "ade_moving_px": 4.0, "psnr_db": 30.0}] * 3}},
        {"success": True},  # not compared
    ]
    assert pool_plan_errors(episodes) == {
        "episodes": 2,
        "plans": 4,
        "ade_px": pytest.approx(7.0 / 4),
        "ade_moving_px": pytest.approx(4.0),
        "psnr_db": pytest.approx(27.5),
    }
    assert pool_plan_errors([{"success": True}]) is None


# -- the episode video -------------------------------------------------------------------------------
def test_compared_frames_show_what_happened_the_flip_plan_and_the_oracle_plan():
    agent, _ = _agent()
    agent.record_plans = True
    oracle = FakeOracle()
    comparison = OracleComparison(oracle)
    agent.plan_hook = comparison
    env = comparison.attach(TransformedEnv(CountingEnv(length=12), InitTracker()))
    td = env.reset()
    steps = []
    for _ in range(12):
        td = agent(td)
        steps.append(td.select(PIXELS, REPLANNED).clone())
        td = env.step(td)["next"]
    traj = torch.stack(steps)
    assert oracle.calls == 2 and [c["step"] for c in comparison.calls] == [0, 8]
    frames = episode_frames(traj, agent, scale=2)
    assert len(frames) == 12
    s = 2 * 16  # a panel: one 16 px view, 2× upscaled
    assert frames[0].shape == (s, 4 * s, 3)  # two camera views, the FLIP plan, the oracle plan
    for t, plan_i, j in ((0, 0, 0), (3, 0, 2), (9, 1, 1)):  # frame j of the plan made at step 0 / 8
        plan = agent.plan_log[plan_i]
        cams = np.concatenate([frame_to_hwc(traj[PIXELS][t, v], 2) for v in range(2)], axis=1)
        flip = draw_tracks(frame_to_hwc(plan["video"][j, 0], 2), plan["flow"][0].transpose(0, 1), j, 2)
        ora = plan["oracle"]
        oracle_panel = draw_tracks(frame_to_hwc(ora["video"][j, 0], 2), ora["flow"][0].transpose(0, 1), j, 2)
        assert np.array_equal(frames[t][:, : 2 * s], cams)
        assert np.array_equal(frames[t][:, 2 * s : 3 * s], flip)
        assert np.array_equal(frames[t][:, 3 * s :], oracle_panel)
    # the oracle panel holds the oracle's frame (value t + 51 at the plan's step), the FLIP panel the stub's (t)
    assert frames[9][0, 3 * s].tolist() == [8 + FRAME_OFFSET] * 3 and frames[9][0, 2 * s].tolist() == [8] * 3
    assert not np.array_equal(frames[0][:, 2 * s : 3 * s], frames[0][:, 3 * s :])


# -- the closed loop and the ladder ------------------------------------------------------------------
def test_each_episode_records_its_plan_errors_and_the_row_pools_them(tmp_path):
    run_dir, started, oracle = _run_dir(tmp_path, "fv"), [], FakeOracle()
    agent, _ = _agent("fv")
    result = evaluate_row(
        _cfg(),
        "flip_fv",
        run_dir,
        tmp_path / "out",
        episodes=2,
        agent=agent,
        make_env=policy_env_factory(started),
        num_init_states=_fifty,
        oracle=oracle,
    )
    header, records = read_episode_log(tmp_path / "out" / EPISODES_FILE)
    assert [(r["task"], r["init_state"], r["length"]) for r in records] == [
        ("fake/0", 40, 5),  # even init states succeed at step 5: one plan
        ("fake/0", 41, 12),  # odd ones run 12 steps: plans at steps 0 and 8
        ("fake/1", 40, 5),
        ("fake/1", 41, 12),
    ]
    for r in records:
        compared = r["plan_vs_oracle"]
        assert compared["plans"] == len(compared["calls"]) == (1 if r["init_state"] == 40 else 2)
        assert [c["step"] for c in compared["calls"]] == [0, 8][: compared["plans"]]
        assert compared["ade_px"] == pytest.approx(ADE_PX)
        assert compared["ade_moving_px"] == pytest.approx(ADE_MOVING_PX)
        assert compared["psnr_db"] == pytest.approx(PSNR_DB, abs=1e-4)
        assert r["compare_seconds"] > 0  # the oracle's time, kept apart from the episode's
    assert oracle.calls == 6 and not oracle.closed  # a given oracle is the caller's to close
    assert result["plan_vs_oracle"]["episodes"] == 4 and result["plan_vs_oracle"]["plans"] == 6
    assert result["plan_vs_oracle"]["ade_px"] == pytest.approx(ADE_PX)
    assert header["info"]["compare_oracle"] is True and "compare_oracle" not in header["setting"]
    assert agent.plan_hook is None  # the agent is left as it was given


def test_outcomes_are_the_same_with_the_comparison_on_and_off(tmp_path):
    run_dir = _run_dir(tmp_path, "fv")
    runs = {}
    for compare in (False, True):
        actions, started = [], []

        def make_env(task_id, init_ids, actions=actions, started=started):
            return TransformedEnv(ActionLogEnv(task_id, init_ids, started, actions), InitTracker())

        result = evaluate_row(
            _cfg(compare),
            "flip_fv",
            run_dir,
            tmp_path / f"out_{compare}",
            episodes=2,
            agent=_noisy_fv_agent(),
            make_env=make_env,
            num_init_states=_fifty,
            oracle=FakeOracle(),
        )
        episodes = [r for rs in result["per_episode"].values() for r in rs]
        runs[compare] = (
            torch.stack(actions),
            [(r["init_state"], r["success"], r["length"]) for r in episodes],
        )
        assert ("plan_vs_oracle" in result) is compare
    (off_actions, off_outcomes), (on_actions, on_outcomes) = runs[False], runs[True]
    assert on_outcomes == off_outcomes == [(40, True, 5), (41, False, 12)] * 2
    assert len({tuple(a.tolist()) for a in off_actions}) > 1  # the actions depend on the noise drawn...
    assert torch.equal(on_actions, off_actions)  # ...and the oracle beside them changes none


def test_compared_videos_hold_the_oracle_panel(tmp_path):
    from flip_rl.annotate.pipeline import read_video

    cfg = _cfg()
    cfg.env.tasks, cfg.eval.video = [0], True
    result = evaluate_row(
        cfg,
        "flip_fv",
        _run_dir(tmp_path, "fv"),
        tmp_path / "out",
        episodes=1,
        agent=_agent("fv")[0],
        make_env=policy_env_factory([]),
        num_init_states=_fifty,
        oracle=FakeOracle(),
    )
    (episode,) = result["per_episode"]["fake/0"]
    video = read_video(episode["video"])  # the planning step's frame only (render on request: not here)
    s = 32
    assert video.shape[1:] == (s, 4 * s, 3)
    # away from the tracks' dots: the oracle's frame at step 0 (t + 51) and the FLIP plan's (t = 0), mp4-coded
    assert abs(int(video[0, 16, 3 * s + 16, 0]) - FRAME_OFFSET) <= 10
    assert int(video[0, 16, 2 * s + 16, 0]) <= 10


def test_the_ladder_compares_its_flip_rows_only_and_resumes_with_the_option_toggled(tmp_path):
    run_dir, started = _run_dir(tmp_path, "fv", "dp"), []
    cfg = _cfg(compare=False)
    cfg.ladder.rows = ["flip_fv", "dp"]
    flip_agent, dp_agent = _agent("fv")[0], _agent("dp")[0]

    def kwargs(crash=None):
        return {
            "flip_fv": {
                "agent": flip_agent,
                "make_env": policy_env_factory(started, crash),
                "num_init_states": _fifty,
                "oracle": FakeOracle(),
            },
            "dp": {"agent": dp_agent, "make_env": policy_env_factory(started), "num_init_states": _fifty},
        }

    with pytest.raises(Crash):  # uncompared, flip_fv dies in task 1's second episode
        run_ladder(cfg, run_dir, episodes=2, row_kwargs=kwargs(crash={1: (1, 1)}))
    cfg.eval.compare_oracle = True
    started.clear()
    result = run_ladder(cfg, run_dir, episodes=2, row_kwargs=kwargs())
    assert started[0] == (1, 41) and len(started) == 5  # flip_fv's missing episode, then dp's four
    assert result["evaluated"] == ["flip_fv", "dp"]
    _, flip = read_episode_log(run_dir / "ladder" / "flip_fv" / EPISODES_FILE)
    assert [("plan_vs_oracle" in r) for r in flip] == [False, False, False, True]  # only the resumed one
    _, dp = read_episode_log(run_dir / "ladder" / "dp" / EPISODES_FILE)
    assert not any("plan_vs_oracle" in r for r in dp)  # dp has no world-model plan to compare
    rows = {r["name"]: r for r in json.loads((run_dir / "ladder" / "ladder.json").read_text())["rows"]}
    assert (
        rows["flip_fv"]["plan_vs_oracle"]["episodes"] == 1 and rows["flip_fv"]["plan_vs_oracle"]["plans"] == 2
    )
    assert rows["dp"]["plan_vs_oracle"] is None
    lines = (run_dir / "ladder" / "ladder.md").read_text().splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    cells = {
        cs[0]: dict(zip(head, cs, strict=True))
        for cs in ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:4])
    }
    assert cells["flip_fv"]["plan ADE vs oracle (px)"] == "2.75 (moving 5.00)"
    assert cells["flip_fv"]["plan PSNR vs oracle (dB)"] == "14.0"
    assert cells["dp"]["plan ADE vs oracle (px)"] == "" and cells["dp"]["plan PSNR vs oracle (dB)"] == ""
    cfg.eval.compare_oracle = False  # changes no outcome: both rows are finished
    started.clear()
    assert run_ladder(cfg, run_dir, episodes=2, row_kwargs=kwargs())["skipped"] == ["flip_fv", "dp"]
    assert started == []


# -- bad input -----------------------------------------------------------------------------------------
def _refused(match: str, fn, *args, **kwargs) -> InputError:
    with pytest.raises(InputError, match=match) as e:
        fn(*args, **kwargs)
    assert "\n" not in str(e.value)
    return e.value


def test_more_than_one_worker_is_refused(tmp_path):
    cfg, started = _cfg(), []
    cfg.eval.workers = 2
    kw = {"agent": _agent("fv")[0], "make_env": policy_env_factory(started), "num_init_states": _fifty}
    run_dir = _run_dir(tmp_path, "fv")
    _refused(
        "eval.compare_oracle plans in this process for one env: eval.workers must be 1, got 2",
        evaluate_row,
        cfg,
        "flip_fv",
        run_dir,
        tmp_path / "out",
        episodes=1,
        oracle=FakeOracle(),
        **kw,
    )
    cfg.ladder.rows = ["dp", "flip_fv"]  # refused before any row runs
    _refused("eval.workers must be 1", run_ladder, cfg, run_dir, episodes=1, row_kwargs={"dp": kw})
    cfg.eval.workers = 0
    _refused(r"eval.workers=0; expected an int >= 1", check_compare_oracle, cfg)
    assert started == []


def test_a_task_whose_expert_cannot_restart_is_refused(tmp_path):
    started = []
    _refused(
        "oracle plans for fake/0: its expert Opaque is no PlanExpert",
        evaluate_row,
        _cfg(),
        "flip_fv",
        _run_dir(tmp_path, "fv"),
        tmp_path / "out",
        episodes=1,
        agent=_agent("fv")[0],
        make_env=policy_env_factory(started),
        num_init_states=_fifty,
        oracle=FakeOracle(expert_factory=lambda suite, task_id: Opaque("fake")),
    )
    assert started == []


def test_a_row_or_agent_without_world_model_plans_is_refused(tmp_path):
    run_dir, started = _run_dir(tmp_path, "fv", "dp"), []
    kw = {"make_env": policy_env_factory(started), "num_init_states": _fifty, "oracle": FakeOracle()}
    for row in ("dp", "oracle_fv", "expert"):
        err = _refused(
            f"ladder row '{row}': eval.compare_oracle compares world-model plans",
            evaluate_row,
            _cfg(),
            row,
            run_dir,
            tmp_path / row,
            episodes=1,
            **kw,
        )
        assert "flip_fv" in str(err)  # the rows it is for
    cfg = _cfg()
    cfg.eval.planner = "oracle"
    _refused("eval.planner='oracle'; expected world_model", check_compare_oracle, cfg)
    _refused(
        "policy variant 'dp' takes no plan",
        evaluate_closed_loop,
        _cfg(),
        run_dir / "policy_dp" / "ckpt",
        agent=_agent("dp")[0],
        episodes=1,
        **kw,
    )
    assert started == []
    check_compare_oracle(copy.deepcopy(_cfg(compare=False)))  # off: nothing to check


@pytest.mark.parametrize("continuation", ["restart", "lockstep"])
def test_the_oracle_planner_continues_as_the_config_says(continuation):
    from types import SimpleNamespace

    from flip_rl.evaluation.plan_compare import make_oracle_planner

    cfg = FlipConfig()
    cfg.eval.oracle_continuation = continuation
    planner = make_oracle_planner(cfg, SimpleNamespace(image_size=32, plan_horizon=4))
    assert planner.continuation == continuation and planner.config.continuation == continuation
    cfg.eval.oracle_continuation = "replay"
    with pytest.raises(InputError, match="continuation='replay'"):
        make_oracle_planner(cfg, SimpleNamespace(image_size=32, plan_horizon=4))
