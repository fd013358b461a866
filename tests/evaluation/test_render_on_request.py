"""``eval.render=agent``: the env renders only the frames the agent reads, and the agent acts as with every frame."""

import cv2
import pytest
import torch
from agents.agent_fakes import CountingEnv, _agent, noisy_dp_agent
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.config import FlipConfig
from flip_rl.data.schema import ACTION, PIXELS, PIXELS_RENDERED, RENDER
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import (
    check_render,
    episode_frames,
    evaluate_closed_loop,
    run_task,
    video_fps,
)

from .parallel_fakes import ActionSumEnvFactory

torch.set_num_threads(1)


def _cfg(workers: int = 1, video: bool = False) -> FlipConfig:
    cfg = FlipConfig()
    cfg.eval.workers = workers
    cfg.eval.video = video
    cfg.policy.acting_threads = 0
    return cfg


def test_the_agent_asks_for_the_frames_its_next_plans_read():
    agent, planner = _agent()  # h = 2, 8 actions per chunk: plans at 0, 8, 16 read frames 7-8, 15-16
    env = TransformedEnv(CountingEnv(length=100), InitTracker())
    collector = Collector(env, agent, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    # the request at step t is for the observation of step t + 1
    assert batch[RENDER].reshape(-1).nonzero().reshape(-1).tolist() == [6, 7, 14, 15, 22, 23]


def test_a_plan_on_a_frame_the_env_did_not_render_is_refused():
    agent, _ = _agent()
    td = CountingEnv()._reset()
    td["is_init"] = torch.ones(1, dtype=torch.bool)
    td[PIXELS_RENDERED] = torch.zeros(1, dtype=torch.bool)
    with pytest.raises(InputError, match="did not render"):
        agent(td)


def test_unread_frames_are_not_rendered_and_the_actions_are_the_same(tmp_path):
    agent = noisy_dp_agent()  # its actions depend on the pixels it reads
    trajs = {}
    for on_request in (False, True):
        env = ActionSumEnvFactory(tmp_path / "log", on_request)(0, [42])  # runs to the 12-step limit
        kept: list = []
        torch.manual_seed(0)
        run_task(agent, env, 1, keep=kept)
        env.close()
        trajs[on_request] = kept[0]
    every, asked = trajs[False], trajs[True]
    torch.testing.assert_close(asked[ACTION], every[ACTION], rtol=0, atol=0)
    rendered = asked[PIXELS_RENDERED].reshape(-1)
    assert rendered.tolist() == [t in (0, 7, 8) for t in range(12)]
    torch.testing.assert_close(asked[PIXELS][rendered], every[PIXELS][rendered], rtol=0, atol=0)
    assert (asked[PIXELS][~rendered] == 0).all()
    # the video: the planning steps' frames, in real time
    frames = episode_frames(asked, agent)
    assert len(frames) == int(asked["agent", "replanned"].sum()) == 2
    assert video_fps(asked, agent) == 20 / 8 and video_fps(every, agent) == 20


def test_the_outcomes_do_not_depend_on_rendering(tmp_path):
    agent = noisy_dp_agent()
    results = {}
    for on_request, workers in ((False, 1), (True, 1), (True, 2)):
        results[on_request, workers] = evaluate_closed_loop(
            _cfg(workers, video=workers == 2),
            "no-checkpoint",
            suite="fake",
            tasks=[0],
            episodes=3,
            out_dir=tmp_path / "eval" if workers == 2 else None,
            agent=agent,
            make_env=ActionSumEnvFactory(tmp_path / "log", on_request),
            num_init_states=lambda task_id: 50,
        )
    outcomes = {
        k: [(r["init_state"], r["success"], r["length"]) for r in v["per_episode"]["fake/0"]]
        for k, v in results.items()
    }
    assert outcomes[True, 1] == outcomes[True, 2] == outcomes[False, 1]
    # the workers skipped the unread frames: their videos hold one frame per chunk (the episodes run 3, 6, 12)
    counts = {}
    for path in (tmp_path / "eval" / "videos").glob("*.mp4"):
        video = cv2.VideoCapture(str(path))
        counts[path.name.split("_")[1]] = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
        video.release()
    assert counts == {"init40": 1, "init41": 1, "init42": 2}


def test_an_unknown_render_setting_is_refused():
    assert check_render("agent") == "on_request" and check_render("every_step") == "every_step"
    with pytest.raises(InputError, match=r"eval\.render="):
        check_render("sometimes")
