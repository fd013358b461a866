"""LIBERO with ``eval.render=agent``: the same episode as with every frame rendered, at a quarter of the renders,
and env worker processes that receive the agent's requests."""

import functools

import pytest
import torch
from agents.agent_fakes import noisy_dp_agent
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from flip_rl.agents.agent import ActingAgent
from flip_rl.config import FlipConfig
from flip_rl.data.schema import ACTION, PIXELS, PIXELS_RENDERED, RENDER, SIM_STATE
from flip_rl.envs.observations import PROPRIO_DIM
from flip_rl.evaluation.closed_loop import make_agent_env, run_task
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims

torch.set_num_threads(1)


def _pixel_reading_agent() -> ActingAgent:
    """A ``dp`` agent at 32 px, both views, h = 2, random weights everywhere (its actions follow the pixels)."""
    dims = PolicyDims(2, 2, 32, PROPRIO_DIM, 8, 3, 4)
    policy = PlanConditionedDiffusionPolicy(noisy_dp_agent().policy.cfg, dims)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in policy.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    return ActingAgent(policy, n_action_steps=8, language_embedding=torch.ones(8))


@pytest.mark.slow  # ~75 s on 2 busy cores: two LIBERO envs, 17 steps each
def test_a_libero_episode_is_the_same_with_only_the_read_frames_rendered():
    cfg = FlipConfig()
    cfg.eval.max_episode_steps = 17  # plans at steps 0, 8 and 16
    agent = _pixel_reading_agent()
    trajs = {}
    for render in ("every_step", "agent"):
        env = make_agent_env(cfg, "libero_10", 0, 32, 0, [0], render=render)
        try:
            if render == "agent":
                check_env_specs(env)
            kept: list = []
            torch.manual_seed(0)
            run_task(agent, env, 1, keep=kept)
        finally:
            env.close()
        trajs[render] = kept[0]
    every, asked = trajs["every_step"], trajs["agent"]
    assert asked.shape[0] == 17 and PIXELS_RENDERED not in every.keys(True)
    torch.testing.assert_close(asked[ACTION], every[ACTION], rtol=0, atol=0)
    torch.testing.assert_close(asked[SIM_STATE], every[SIM_STATE], rtol=0, atol=0)
    assert (every[ACTION].std(0) > 0).any()  # not a constant policy
    rendered = asked[PIXELS_RENDERED].reshape(-1)
    assert rendered.nonzero().reshape(-1).tolist() == [0, 7, 8, 15, 16]
    torch.testing.assert_close(asked[PIXELS][rendered], every[PIXELS][rendered], rtol=0, atol=0)
    assert (asked[PIXELS][~rendered] == 0).all()


def _one_env(cfg: FlipConfig):
    return make_agent_env(cfg, "libero_10", 0, 32, 0, [0], render="agent")


@pytest.mark.slow  # ~40 s: a LIBERO env in a worker process
def test_a_parallel_env_worker_renders_only_on_request():
    threads = torch.get_num_threads()
    env = ParallelEnv(1, functools.partial(_one_env, FlipConfig()), metadata_from_workers=True)
    try:
        td = env.reset()
        assert td[PIXELS_RENDERED].all() and td[PIXELS].any()
        flags = []
        for render in (False, True):
            td["action"] = torch.zeros(1, 7)
            td[RENDER] = torch.full((1, 1), render)
            td = step_mdp(env.step(td), exclude_action=True)
            flags.append((bool(td[PIXELS_RENDERED].all()), bool(td[PIXELS].any())))
        assert flags == [(False, False), (True, True)]
    finally:
        env.close()
        torch.set_num_threads(threads)  # ParallelEnv.close raises this process's thread count
