"""The planner's module protocols: the real modules satisfy them, and they alone can drive the planner."""

import dataclasses
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from flip_rl.config import FlipConfig
from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PLAN_FLOWS,
    PLAN_VIDEOS,
    PRED_FUTURE_LATENTS,
    PRED_FUTURE_PIXELS,
)
from flip_rl.errors import InputError
from flip_rl.modules.action import ActionShapes, FlowCVAE, make_action_module
from flip_rl.modules.action_diffusion import FlowDiffusion
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import FlowConditionedVideoDiT
from flip_rl.modules.value import LIVValue
from flip_rl.planners import world_model
from flip_rl.planners.beam_search import BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes
from flip_rl.planners.protocols import (
    ClipGenerator,
    ClipScorer,
    DynamicsModel,
    FlowProposer,
    FrameDecoder,
    HistoryEncoder,
    LatentClipGenerator,
    missing_members,
)
from flip_rl.planners.world_model import FlipWorldModel, generators_from_seeds
from flip_rl.planners.world_model_env import FlipWorldModelEnv
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.testing.world_models import random_world_model

from .standins import StandInAction, StandInDynamics, StandInValue

SHAPES = WorldShapes(history=2, views=2, image_size=32, horizon=4, num_points=16, embedding_dim=16)
R, N = 2, 3


def tiny_config() -> FlipConfig:
    cfg = FlipConfig()
    cfg.action.hidden, cfg.action.enc_layers, cfg.action.dec_layers = 32, 1, 1
    cfg.action.diffusion_inference_steps = 2
    cfg.dynamics.hidden, cfg.dynamics.depth = 32, 2
    cfg.autoencoder.block_out_channels, cfg.autoencoder.norm_num_groups = [8, 8], 4
    cfg.value.conv_channels, cfg.value.frame_dim, cfg.value.embed_dim = [8, 8], 16, 16
    cfg.value.language_hidden = 32
    cfg.planner.num_inference_steps = 2
    return cfg


@pytest.fixture(scope="module")
def modules() -> dict[str, nn.Module]:
    torch.set_num_threads(1)
    cfg = tiny_config()
    wm = random_world_model(SHAPES, cfg)
    cfg.action.variant = "diffusion"
    shapes = ActionShapes(
        SHAPES.history, SHAPES.horizon, SHAPES.views, SHAPES.embedding_dim, SHAPES.image_size
    )
    diffusion = make_action_module(cfg.action, shapes).eval()
    return {"cvae": wm.action, "diffusion": diffusion, "dynamics": wm.dynamics, "value": wm.value}


@pytest.fixture(scope="module")
def sample() -> TensorDict:
    s = make_synthetic_sample(R, history=2, horizon=4, views=2, image_size=32, grid=4, embedding_dim=16)
    return s.select(HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING)


def test_the_real_modules_satisfy_their_protocols(modules):
    assert isinstance(modules["cvae"], FlowCVAE) and isinstance(modules["cvae"], FlowProposer)
    assert isinstance(modules["diffusion"], FlowDiffusion) and isinstance(modules["diffusion"], FlowProposer)
    dyn = modules["dynamics"]
    assert isinstance(dyn, FlowConditionedVideoDiT)
    for protocol in (HistoryEncoder, ClipGenerator, DynamicsModel, LatentClipGenerator):
        assert isinstance(dyn, protocol), missing_members(dyn, protocol)
    assert isinstance(dyn.autoencoder, LatentAutoencoder) and isinstance(dyn.autoencoder, FrameDecoder)
    assert isinstance(modules["value"], LIVValue) and isinstance(modules["value"], ClipScorer)
    assert not isinstance(nn.Linear(2, 2), ClipScorer)
    assert missing_members(nn.Linear(2, 2), ClipScorer) == ["encode_language", "frames_read", "score"]


@pytest.mark.parametrize("name", ["cvae", "diffusion"])
def test_flow_proposers_return_the_documented_flows(modules, sample, name):
    action: FlowProposer = modules[name]
    query = sample.get(FLOW_POINTS)[:, :, :1]  # R×V×1×K×2
    td = TensorDict(
        dict(
            zip(
                action.in_keys,
                (sample.get(HISTORY_PIXELS), query, sample.get(LANGUAGE_EMBEDDING)),
                strict=True,
            )
        ),
        batch_size=[R],
    )
    flows = action.generate(td, N, generator=generators_from_seeds(torch.arange(R * N)))
    v, length, k = SHAPES.views, SHAPES.horizon, SHAPES.num_points
    assert flows.shape == (R, N, v, length, k, 2) and flows.is_floating_point()
    assert torch.allclose(flows[:, :, :, 0], query[:, None, :, 0].expand(R, N, v, k, 2))
    if name == "cvae":  # per-row generators: a row's flows do not depend on the rows beside it
        alone = action.generate(td[1:], N, generator=generators_from_seeds(torch.arange(N, 2 * N)))
        assert torch.allclose(alone[0], flows[1], atol=1e-3)  # batched matmuls: last float bits differ
        other = action.generate(td[1:], N, generator=generators_from_seeds(torch.arange(N) + 100))
        assert not torch.allclose(other[0], flows[1], atol=1e-3)


def test_the_dynamics_module_encodes_samples_and_decodes_as_documented(modules, sample):
    dyn = modules["dynamics"]
    c, lh, lw = dyn.generator.latent_shape
    td = TensorDict({k: sample.get(k) for k in dyn.in_keys}, batch_size=[R])
    encoding = dyn.encode_history(td)
    assert encoding.shape == (R, SHAPES.history, SHAPES.views, c, lh, lw)
    gens = lambda: generators_from_seeds(torch.arange(R))  # noqa: E731
    latents = dyn.generate_latents(td.clone(), 2, generator=gens(), history_encoding=encoding, sampler="ddpm")
    assert latents.shape == (R, SHAPES.horizon, SHAPES.views, c, lh, lw)
    out = dyn.generate(td.clone(), 2, generator=gens(), history_encoding=encoding, sampler="ddpm")
    frames = out.get(dyn.out_keys[0])
    s = SHAPES.image_size
    assert dyn.out_keys[0] == PRED_FUTURE_PIXELS and frames.dtype == torch.uint8
    assert frames.shape == (R, SHAPES.horizon, SHAPES.views, 3, s, s)
    assert torch.equal(out.get(PRED_FUTURE_LATENTS), latents)  # the same sampler, the same noise
    assert torch.equal(dyn.autoencoder.decode_frames(latents), frames)


def test_the_value_module_scores_as_documented(modules, sample):
    value = modules["value"]
    s = SHAPES.image_size
    frames = torch.randint(0, 256, (R, SHAPES.horizon, SHAPES.views, 3, s, s), dtype=torch.uint8)
    latent = value.encode_language(sample.get(LANGUAGE_EMBEDDING))
    assert latent.shape == (R, tiny_config().value.embed_dim)
    by_latent = value.score(frames, language_latent=latent)
    assert by_latent.shape == (R,) and by_latent.is_floating_point()
    assert torch.allclose(value.score(frames, sample.get(LANGUAGE_EMBEDDING)), by_latent)
    assert value.frames_read == (value.clip_length, value.network.view)


# -- fakes that satisfy the protocols and nothing more (plain objects, not nn.Modules) ------------------
class FakeProposer:
    """Each sample moves every point right by its sample index + 1 pixels per step."""

    in_keys = (HISTORY_PIXELS, FLOW_POINTS, LANGUAGE_EMBEDDING)

    def generate(self, tensordict, num_samples, /, generator=None):
        query = tensordict.get(FLOW_POINTS)[:, :, 0]  # R×V×K×2
        steps = torch.arange(SHAPES.horizon, dtype=torch.float32)
        speed = torch.arange(1, num_samples + 1, dtype=torch.float32)
        shift = torch.zeros(num_samples, SHAPES.horizon, 2)
        shift[..., 0] = speed[:, None] * steps
        return query[:, None, :, None] + shift[None, :, None, :, None, :]  # R×N×V×L×K×2


class FakeDynamics:
    """Frames: the last history frame, brightened by the flow's mean u-displacement."""

    in_keys = (HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING)
    out_keys = (PRED_FUTURE_PIXELS,)

    def encode_history(self, tensordict, /):
        return tensordict.get(HISTORY_PIXELS)[:, -1].float()  # R×V×3×H×W

    def generate(
        self, tensordict, num_inference_steps, /, generator=None, *, history_encoding=None, sampler=None
    ):
        flows = tensordict.get(FLOW_POINTS)
        du = (flows[..., 0] - flows[:, :, :1, :, 0]).mean(dim=(1, 3))  # R×L
        frames = history_encoding[:, None] + 10 * du[:, :, None, None, None, None]
        tensordict.set(PRED_FUTURE_PIXELS, frames.clamp(0, 255).to(torch.uint8))
        return tensordict


class FakeDecoder:
    def decode_frames(self, latents, /):
        return latents.clamp(0, 255).round().to(torch.uint8)


class FakeLatentDynamics(FakeDynamics):
    """The same frames, sampled as "latents" (the frames as floats) and decoded by a fake autoencoder."""

    autoencoder = FakeDecoder()
    denoiser = nn.Identity()

    def generate_latents(
        self, tensordict, num_inference_steps, /, generator=None, *, history_encoding=None, sampler=None
    ):
        out = self.generate(tensordict, num_inference_steps, history_encoding=history_encoding)
        return out.get(PRED_FUTURE_PIXELS).float()


class FakeScorer:
    """The mean brightness of the last frame of view 0."""

    frames_read = (1, 0)

    def encode_language(self, language_embedding, /):
        return language_embedding

    def score(self, frames, language_embedding=None, /, *, language_latent=None):
        return frames[:, -1, 0].float().mean(dim=(1, 2, 3)) + 0 * language_latent.sum(-1)


@pytest.mark.parametrize("dynamics", [FakeDynamics, FakeLatentDynamics])
def test_fakes_satisfying_only_the_protocols_drive_one_planning_step(dynamics):
    wm = FlipWorldModel(FakeProposer(), dynamics(), FakeScorer(), num_inference_steps=1)
    assert wm.has_latents == (dynamics is FakeLatentDynamics)
    env = FlipWorldModelEnv(wm, **dataclasses.asdict(SHAPES))
    s = make_synthetic_sample(R, history=2, horizon=4, views=2, image_size=32, grid=4, embedding_dim=16)
    start = env.reset(s.select(HISTORY_PIXELS, LANGUAGE_EMBEDDING))
    plan = BeamSearchPlanner(env, beams=1, candidates=3, steps=1, lazy_decode=True)(start.clone())
    flows = plan.get(PLAN_FLOWS)
    assert flows.shape == (R, 1, SHAPES.views, SHAPES.horizon, SHAPES.num_points, 2)
    # the fastest-moving candidate makes the brightest clip, so it is chosen
    assert torch.allclose(flows[:, 0, :, -1, :, 0] - flows[:, 0, :, 0, :, 0], torch.full((), 3.0 * 3))
    assert plan.get(PLAN_VIDEOS).dtype == torch.uint8
    assert set(wm.timings) >= {"action", "dynamics", "value"}
    assert ("decode" in wm.timings) == wm.has_latents


def test_the_planner_refuses_a_module_that_misses_its_protocol():
    with pytest.raises(InputError, match="dynamics module StandInAction has no encode_history"):
        FlipWorldModel(StandInAction(4), StandInAction(4), StandInValue(16))
    with pytest.raises(InputError, match="in_keys"):
        bad = StandInAction(4)
        bad.in_keys = (HISTORY_PIXELS,)
        FlipWorldModel(bad, StandInDynamics(), StandInValue(16))


def test_the_world_model_calls_only_the_protocols():
    source = Path(world_model.__file__).read_text()
    assert "inspect." not in source and "import inspect" not in source
    assert "except TypeError" not in source
