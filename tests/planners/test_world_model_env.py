import pytest
import torch
from torchrl.envs.utils import check_env_specs

from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.errors import InputError
from flip_rl.planners.rollout import FlowSamplingPolicy, autoregressive_rollout
from flip_rl.planners.world_model_env import CLIP_PIXELS, QUERY_POINTS, SEED

from .standins import SHAPES, make_env, make_start


def test_check_env_specs_passes(env):
    check_env_specs(env)
    check_env_specs(env, tensordict=env.reset(make_start(2)))


def test_step_appends_the_generated_clip_and_rewards_its_value(env, start):
    td = env.reset(start.clone())
    assert torch.equal(td.get(HISTORY_PIXELS), start.get(HISTORY_PIXELS))
    assert (td.get(CLIP_PIXELS) == td.get(HISTORY_PIXELS)[:, -1:]).all()
    policy = FlowSamplingPolicy(env)
    td = env.step(policy(td))
    nxt = td.get("next")
    clip = nxt.get(CLIP_PIXELS)
    assert clip.shape == (1, SHAPES["horizon"], SHAPES["views"], 3, 16, 16)
    history = torch.cat([start.get(HISTORY_PIXELS), clip], dim=1)[:, -SHAPES["history"] :]
    assert torch.equal(nxt.get(HISTORY_PIXELS), history)
    value = env.world_model.score(clip, start.get(LANGUAGE_EMBEDDING))
    assert torch.allclose(nxt.get("reward")[:, 0], value)
    assert not nxt.get("done").any()


def test_rightward_flow_gives_brighter_clip_and_higher_reward(env, start):
    td = env.reset(start.clone())
    query = td.get(QUERY_POINTS)
    steps = torch.arange(SHAPES["horizon"], dtype=torch.float32)[None, None, :, None, None]
    rewards = []
    for du in (-2.0, 0.0, 2.0):
        flow = query[:, :, None] + steps * torch.tensor([du, 0.0])
        step = td.clone().set(env.flow_key, flow).set(SEED, torch.tensor([7]))
        rewards.append(float(env.step(step).get(("next", "reward"))))
    assert rewards[0] < rewards[1] < rewards[2]


def test_rollout_with_a_flow_policy_and_seeding():
    env = make_env()
    start = make_start(2)
    r1 = autoregressive_rollout(env, start, 3, seed=1)
    r2 = autoregressive_rollout(env, start, 3, seed=1)
    r3 = autoregressive_rollout(env, start, 3, seed=2)
    assert r1.batch_size == (2, 3)
    assert torch.equal(r1.get(("next", CLIP_PIXELS)), r2.get(("next", CLIP_PIXELS)))
    assert not torch.equal(r1.get(("next", CLIP_PIXELS)), r3.get(("next", CLIP_PIXELS)))
    # the history of step t+1 is the history of step t shifted by the clip
    assert torch.equal(r1.get(HISTORY_PIXELS)[:, 1], r1.get(("next", HISTORY_PIXELS))[:, 0])
    # a random policy (from the action spec) also runs
    assert env.rollout(2, tensordict=env.reset(start.clone()), auto_reset=False).batch_size == (2, 2)


def test_bad_reset_input_raises():
    env = make_env()
    start = make_start(1)
    start.set(HISTORY_PIXELS, start.get(HISTORY_PIXELS)[:, :1])
    with pytest.raises(InputError, match="history"):
        env.reset(start)
    with pytest.raises(InputError, match="views"):
        type(env)(env.world_model, **{**SHAPES, "views": 0})
