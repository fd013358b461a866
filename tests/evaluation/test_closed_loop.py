import numpy as np
import pytest
import torch
from agents.agent_fakes import CountingEnv, _agent
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.agents.agent import REPLANNED
from flip_rl.data.schema import PIXELS
from flip_rl.evaluation.closed_loop import episode_frames, run_task, summarize, wilson_interval

torch.set_num_threads(1)


def test_wilson_interval():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_run_task_counts_successes_lengths_and_writes_videos(tmp_path):
    agent, planner = _agent()
    agent.record_plans = True
    env = TransformedEnv(CountingEnv(length=30, success_at=11), InitTracker())
    results = run_task(agent, env, episodes=2, video_dir=tmp_path, desc="fake")
    assert [r["success"] for r in results] == [True, True]
    assert [r["length"] for r in results] == [11, 11]  # ends at the first successful step
    assert all(r["planning_seconds"] > 0 and r["env_seconds"] >= 0 for r in results)
    assert len(list(tmp_path.glob("fake_*_ok.mp4"))) >= 1
    summary = summarize({"fake/0": results})
    assert summary["success_rate"] == 1.0 and summary["mean_length"] == 11
    assert summary["tasks"]["fake/0"]["ci95"][1] == 1.0


def test_failed_episodes_run_to_the_step_limit():
    agent, _ = _agent()
    env = TransformedEnv(CountingEnv(length=9), InitTracker())
    results = run_task(agent, env, episodes=1)
    assert results[0]["success"] is False and results[0]["length"] == 9
    summary = summarize({"a": results, "b": []})
    assert summary["episodes"] == 1 and summary["tasks"]["b"]["episodes"] == 0


def test_episode_frames_show_views_and_plan():
    agent, _ = _agent()
    agent.record_plans = True
    env = TransformedEnv(CountingEnv(length=10), InitTracker())
    td = env.reset()
    steps = []
    for _ in range(10):
        td = agent(td)
        steps.append(td.select(PIXELS, REPLANNED).clone())
        td = env.step(td)["next"]
    traj = torch.stack(steps)
    frames = episode_frames(traj, agent, scale=2)
    assert len(frames) == 10
    # two camera views + the plan's first view, clean and under its flow tracks, 2× upscaled
    assert frames[0].shape == (32, 4 * 32, 3)
    plan, tracked = frames[0][:, 64:96], frames[0][:, 96:]
    assert not np.array_equal(plan, tracked)  # the tracks are drawn on the copy only
