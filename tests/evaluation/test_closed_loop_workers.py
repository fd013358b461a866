"""``eval.workers``: episodes in parallel env processes, the same outcomes as one after another."""

import pytest
import torch
from agents.agent_fakes import _agent, noisy_dp_agent

from flip_rl.config import FlipConfig
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import EPISODES_FILE, evaluate_closed_loop, read_episode_log

from .parallel_fakes import ActionSumEnvFactory, started

torch.set_num_threads(1)


class Interrupted(RuntimeError):
    pass


def _cfg(workers: int, video: bool = False) -> FlipConfig:
    cfg = FlipConfig()
    cfg.eval.workers = workers
    cfg.eval.video = video
    cfg.policy.acting_threads = 0
    return cfg


def _eval(cfg, agent, log, out=None, episodes=3, tasks=(0,)):
    return evaluate_closed_loop(
        cfg,
        "no-checkpoint",
        suite="fake",
        tasks=list(tasks),
        episodes=episodes,
        out_dir=out,
        agent=agent,
        make_env=ActionSumEnvFactory(log),
        num_init_states=lambda task_id: 50,
    )


def _outcomes(result):
    return {
        task: [(r["init_state"], r["success"], r["length"]) for r in rs]
        for task, rs in result["per_episode"].items()
    }


def test_two_workers_give_the_outcomes_of_one(tmp_path):
    agent = noisy_dp_agent()  # a stochastic (DDIM) policy: each episode's noise comes from its own seed
    one = _eval(_cfg(1), agent, tmp_path / "one.log")
    two = _eval(_cfg(2, video=True), agent, tmp_path / "two.log", out=tmp_path / "eval")
    assert _outcomes(two) == _outcomes(one)
    assert [r["init_state"] for r in two["per_episode"]["fake/0"]] == [40, 41, 42]
    assert sorted(started(tmp_path / "two.log")) == [(0, 40), (0, 41), (0, 42)]  # each init state once
    assert len({r["length"] for r in one["per_episode"]["fake/0"]}) > 1  # the actions decide the outcome
    videos = sorted(p.name for p in (tmp_path / "eval" / "videos").glob("*.mp4"))
    assert [v.split("_")[1] for v in videos] == ["init40", "init41", "init42"]


def test_an_interrupted_parallel_eval_resumes_with_the_missing_episodes(tmp_path):
    agent = noisy_dp_agent()
    out, log = tmp_path / "eval", tmp_path / "started.log"

    def interrupt_once_recorded(module, args):  # the step after the first episode(s) ended: 2 still to run
        if read_episode_log(out / EPISODES_FILE)[1]:
            raise Interrupted("stop")

    hook = agent.register_forward_pre_hook(interrupt_once_recorded)
    with pytest.raises(Interrupted):
        _eval(_cfg(2), agent, log, out=out, episodes=4)
    hook.remove()
    _, done = read_episode_log(out / EPISODES_FILE)
    finished = sorted(r["init_state"] for r in done)
    assert 1 <= len(finished) <= 2

    log.unlink()
    result = _eval(_cfg(2), agent, log, out=out, episodes=4)
    assert sorted(i for _, i in started(log)) == sorted(set(range(40, 44)) - set(finished))
    assert result["resumed"] == len(finished) and result["episodes"] == 4
    assert _outcomes(result) == _outcomes(_eval(_cfg(1), agent, tmp_path / "one.log", episodes=4))
    _, every = read_episode_log(out / EPISODES_FILE)
    assert sorted(r["init_state"] for r in every) == [40, 41, 42, 43]  # each episode once in the file


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_bad_worker_counts_are_refused(tmp_path, workers):
    agent, _ = _agent("dp")
    with pytest.raises(InputError, match=r"eval\.workers="):
        _eval(_cfg(workers), agent, tmp_path / "x.log")
    assert not (tmp_path / "x.log").exists()


@pytest.mark.slow  # ~70 s on 2 busy cores: LIBERO envs in this process and in two workers
def test_two_libero_workers_start_the_init_states_asked(tmp_path):
    from flip_rl.agents.agent import ActingAgent
    from flip_rl.envs.observations import PROPRIO_DIM
    from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims

    cfg = _cfg(1)
    cfg.eval.max_episode_steps = 3
    dims = PolicyDims(2, 2, 32, PROPRIO_DIM, 8, 3, 4)
    agent = ActingAgent(
        PlanConditionedDiffusionPolicy(noisy_dp_agent().policy.cfg, dims),
        n_action_steps=2,
        language_embedding=torch.ones(8),
    )
    results = {}
    for workers in (1, 2):
        cfg.eval.workers = workers
        results[workers] = evaluate_closed_loop(
            cfg, "no-checkpoint", suite="libero_10", tasks=[0], episodes=2, agent=agent
        )
    assert _outcomes(results[2]) == _outcomes(results[1]) == {"libero_10/0": [(40, False, 3), (41, False, 3)]}
