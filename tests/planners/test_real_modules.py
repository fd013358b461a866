"""The planner on the real (tiny, randomly initialised) action / dynamics / value modules."""

import pytest
import torch

pytest.importorskip("flip_rl.modules.dynamics")
pytest.importorskip("flip_rl.modules.action")
pytest.importorskip("flip_rl.modules.value")

from torchrl.envs import TransformedEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402
from torchrl.modules.planners import CEMPlanner  # noqa: E402

from flip_rl.config import FlipConfig  # noqa: E402
from flip_rl.data.schema import FLOW_PRIOR, HISTORY_PIXELS, LANGUAGE_EMBEDDING, QUERY_POINTS  # noqa: E402
from flip_rl.planners.beam_search import BeamSearchPlanner  # noqa: E402
from flip_rl.planners.factory import WorldShapes, make_world_model_env  # noqa: E402
from flip_rl.planners.flow_action import FlowActionAdapter  # noqa: E402
from flip_rl.planners.loop_planner import LoopBeamSearchPlanner  # noqa: E402
from flip_rl.planners.rollout import autoregressive_rollout  # noqa: E402
from flip_rl.testing.samples import make_synthetic_sample  # noqa: E402
from flip_rl.testing.world_models import random_world_model  # noqa: E402

SHAPES = WorldShapes(history=2, views=2, image_size=32, horizon=4, num_points=16, embedding_dim=16)


def tiny_config() -> FlipConfig:
    cfg = FlipConfig()
    cfg.action.hidden, cfg.action.enc_layers, cfg.action.dec_layers = 32, 1, 1
    cfg.dynamics.hidden, cfg.dynamics.depth = 32, 2
    cfg.autoencoder.block_out_channels, cfg.autoencoder.norm_num_groups = [8, 8], 4
    cfg.value.conv_channels, cfg.value.frame_dim, cfg.value.embed_dim = [8, 8], 16, 16
    cfg.value.language_hidden = 32
    cfg.planner.num_inference_steps = 2
    return cfg


@pytest.fixture(scope="module")
def env():
    torch.set_num_threads(1)
    return make_world_model_env(random_world_model(SHAPES, tiny_config()), SHAPES)


@pytest.fixture(scope="module")
def start(env):
    s = make_synthetic_sample(2, history=2, horizon=4, views=2, image_size=32, grid=4, embedding_dim=16)
    return env.reset(s.select(HISTORY_PIXELS, LANGUAGE_EMBEDDING))


def test_check_env_specs_on_the_real_world_model(env, start):
    check_env_specs(env, tensordict=start[:1].clone())


def test_torchrl_cem_planner_on_the_real_world_model(env, start):
    adapted = TransformedEnv(env, FlowActionAdapter())
    planner = CEMPlanner(adapted, planning_horizon=1, optim_steps=1, num_candidates=3, top_k=2)
    td = planner(adapted.reset(start.select(HISTORY_PIXELS, LANGUAGE_EMBEDDING)))
    flow = adapted.transform.flow_from_action(td.get("action"), td.get(QUERY_POINTS), td.get(FLOW_PRIOR))
    assert flow.shape == (2, SHAPES.views, SHAPES.horizon, SHAPES.num_points, 2)
    assert torch.isfinite(flow).all() and flow.min() >= 0 and flow.max() <= SHAPES.image_size


def test_batched_and_loop_make_the_same_choices(env, start):
    kw = dict(beams=2, candidates=3, steps=2, replace_every=1)
    batched = BeamSearchPlanner(env, **kw)
    looped = LoopBeamSearchPlanner(env, **kw)
    a, b = batched(start.clone()), looped(start.clone())
    for ta, tb in zip(batched.trace, looped.trace, strict=True):
        assert torch.equal(ta["choice"], tb["choice"])
        # values are cos / (1 - gamma), up to 50: one grey level in a few pixels moves them ~1e-3
        assert torch.allclose(ta["reward"], tb["reward"], atol=2e-2)
    # batched matmuls differ from single-row ones in the last float bits: flows agree to 1e-3 px,
    # frames to one grey level after rounding
    assert torch.allclose(a.get(("plan", "flows")), b.get(("plan", "flows")), atol=1e-3)
    diff = (a.get(("plan", "videos")).float() - b.get(("plan", "videos")).float()).abs()
    assert diff.max() <= 1 and diff.mean() < 0.01


def test_one_by_one_equals_rollout_on_real_modules(env, start):
    plan = BeamSearchPlanner(env, beams=1, candidates=1, steps=2, seed=4)(start.clone())
    roll = autoregressive_rollout(env, start, 2, seed=4)
    assert torch.equal(plan.get(("plan", "flows")), roll.get("action"))
    assert torch.equal(plan.get(("plan", "videos")), roll.get(("next", "clip", "pixels")))


def test_ancestral_ddpm_sampler_runs_and_is_seeded(env, start):
    wm = env.world_model
    old = wm.sampler, wm.num_inference_steps
    wm.sampler, wm.num_inference_steps = "ddpm", 3
    try:
        p1 = BeamSearchPlanner(env, beams=2, candidates=2, steps=1)(start.clone())
        p2 = BeamSearchPlanner(env, beams=2, candidates=2, steps=1)(start.clone())
        p3 = BeamSearchPlanner(env, beams=2, candidates=2, steps=1, seed=9)(start.clone())
    finally:
        wm.sampler, wm.num_inference_steps = old
    assert torch.equal(p1.get(("plan", "videos")), p2.get(("plan", "videos")))
    assert not torch.equal(p1.get(("plan", "videos")), p3.get(("plan", "videos")))


def test_a_bundled_module_can_still_be_trained(env, start):
    from flip_rl.objectives.action import make_action_loss

    action = env.world_model.action
    action.train()
    try:
        env.world_model.propose(
            start.get(HISTORY_PIXELS), start.get(QUERY_POINTS), start.get(LANGUAGE_EMBEDDING), 2
        )
        assert action.training and all(p.requires_grad for p in action.parameters())
        batch = make_synthetic_sample(
            2, history=2, horizon=4, views=2, image_size=32, grid=4, embedding_dim=16
        )
        loss = make_action_loss(action)(batch)
        loss["loss_ade"].backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in action.parameters())
    finally:
        action.zero_grad(set_to_none=True)
        action.eval()
