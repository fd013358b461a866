import pytest
import torch
from tensordict import TensorDict

from flip_rl.config import AutoencoderConfig, DynamicsConfig
from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PRED_FUTURE_LATENTS,
)
from flip_rl.errors import InputError
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import FlowConditionedVideoDiT, build_dynamics_module, fold_views
from flip_rl.planners.world_model import FlipWorldModel, generators_from_seeds, visible_from_flow
from flip_rl.planners.world_model_env import QUERY_POINTS

from .standins import SHAPES, StandInAction, StandInDynamics, StandInValue, make_start, make_world_model


def _inputs(batch=3):
    s = make_start(batch)
    return s.get(HISTORY_PIXELS), s.get(QUERY_POINTS), s.get(LANGUAGE_EMBEDDING)


def test_shapes_and_dtypes():
    wm = make_world_model()
    hist, query, lang = _inputs(3)
    flows = wm.propose(hist, query, lang, 4)
    v, length, k = SHAPES["views"], SHAPES["horizon"], SHAPES["num_points"]
    assert flows.shape == (3, 4, v, length, k, 2) and flows.dtype == torch.float32
    assert torch.allclose(flows[:, :, :, 0], query[:, None].expand(3, 4, v, k, 2))  # starts at the grid
    clip = wm.imagine(hist, flows[:, 0], lang)
    s = SHAPES["image_size"]
    assert clip.shape == (3, length, v, 3, s, s) and clip.dtype == torch.uint8
    assert wm.score(clip, lang).shape == (3,)
    assert set(wm.timings) == {"action", "dynamics", "value"} and all(t > 0 for t in wm.timings.values())


def test_per_row_generators_make_rows_independent_of_the_batch():
    wm = make_world_model()
    hist, query, lang = _inputs(3)
    seeds = torch.arange(6).reshape(3, 2) + 100
    batched = wm.propose(hist, query, lang, 2, generators_from_seeds(seeds))
    alone = wm.propose(hist[1:2], query[1:2], lang[1:2], 2, generators_from_seeds(seeds[1]))
    assert torch.equal(batched[1], alone[0])
    clips = wm.imagine(hist, batched[:, 0], lang, generators_from_seeds(seeds[:, 0]))
    clip1 = wm.imagine(hist[1:2], batched[1:2, 0], lang[1:2], generators_from_seeds(seeds[1:2, 0]))
    assert torch.equal(clips[1], clip1[0])
    other = wm.propose(hist, query, lang, 2, generators_from_seeds(seeds + 1))
    assert not torch.equal(other, batched)


def test_history_index_maps_candidates_to_histories_and_encodes_once():
    class EncodingDynamics(StandInDynamics):
        def __init__(self):
            super().__init__()
            self.encoded: list[int] = []

        def encode_history(self, td):
            self.encoded.append(td.batch_size[0])
            return super().encode_history(td)

        def generate(self, td, num_inference_steps, generator=None, *, history_encoding=None, sampler=None):
            assert torch.equal(history_encoding, td.get(HISTORY_PIXELS))
            return super().generate(td, num_inference_steps, generator, history_encoding=history_encoding)

    dyn = EncodingDynamics()
    wm = FlipWorldModel(StandInAction(SHAPES["horizon"]), dyn, StandInValue(SHAPES["embedding_dim"]))
    hist, query, lang = _inputs(2)
    flows = wm.propose(hist, query, lang, 3).flatten(0, 1)
    index = torch.tensor([0, 0, 0, 1, 1, 1])
    clip = wm.imagine(hist, flows, lang, None, index)
    assert clip.shape[0] == 6 and dyn.encoded == [2] and dyn.calls == [6]


def test_visibility_is_inside_the_image():
    pts = torch.tensor([[0.0, 0.0], [15.9, 3.0], [16.0, 3.0], [-0.1, 2.0]])
    assert visible_from_flow(pts, 16, 16).tolist() == [True, True, False, False]


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(InputError, match="amp_dtype"):
        make_world_model(amp_dtype="fp8")
    with pytest.raises(
        InputError, match="Linear has no encode_language, no frames_read, no score: .*ClipScorer"
    ):
        FlipWorldModel(StandInAction(3), StandInDynamics(), torch.nn.Linear(2, 2))
    wm = make_world_model()
    hist, query, lang = _inputs(2)
    with pytest.raises(InputError, match="one per output row"):
        wm.propose(hist, query, lang, 2, generators_from_seeds(torch.arange(3)))
    with pytest.raises(InputError, match="history_index"):
        wm.imagine(hist, wm.propose(hist, query, lang, 2).flatten(0, 1), lang)


def test_modules_handed_in_keep_their_grads_and_training_mode():
    class ModeRecordingValue(StandInValue):
        def score(self, frames, language=None, *, language_latent=None):
            self.seen_training = self.training
            return super().score(frames, language, language_latent=language_latent)

    action, dynamics = StandInAction(SHAPES["horizon"]), StandInDynamics()
    value = ModeRecordingValue(SHAPES["embedding_dim"])
    value.lang.requires_grad_(True)
    dynamics.eval()  # a module the caller left in eval mode stays there
    wm = FlipWorldModel(action, dynamics, value)
    hist, query, lang = _inputs(2)
    clip = wm.imagine(hist, wm.propose(hist, query, lang, 1)[:, 0], lang)
    scores = wm.score(clip, lang)
    assert value.seen_training is False  # eval mode during the call
    assert not scores.requires_grad  # no graph built while planning
    assert action.training and value.training and not dynamics.training
    assert all(p.requires_grad for m in (action, dynamics, value) for p in m.parameters())
    loss = value.score(clip, lang).sum()  # the caller can still train it
    loss.backward()
    assert value.lang.grad is not None


def tiny_dynamics(**kw) -> FlowConditionedVideoDiT:
    """A randomly initialised DiT for the stand-in shapes (16×16 frames, 8×8 latents)."""
    torch.manual_seed(0)
    ae_cfg = AutoencoderConfig(kind="kl", block_out_channels=[8, 8], norm_num_groups=4)
    ae = LatentAutoencoder(ae_cfg, SHAPES["image_size"])
    return build_dynamics_module(DynamicsConfig(hidden=32, depth=2, heads=2, patch_size=2, **kw), ae, SHAPES)


@pytest.mark.parametrize("sampler", ["ddim", "dpmsolver", "ddpm"])
def test_every_sampler_imagines_future_latents_of_a_residual_learned_variance_model(sampler):
    """A denoiser that always predicts one clean residual sample: each sampler returns the future latents
    (the residual + the last history latent), DDPM with its learned variance at the min end."""
    dyn = tiny_dynamics(residual=True, learn_sigma=True, prediction_type="sample")
    wm = FlipWorldModel(
        StandInAction(SHAPES["horizon"]),
        dyn,
        StandInValue(SHAPES["embedding_dim"]),
        num_inference_steps=4,
        sampler=sampler,
    )
    hist, query, lang = _inputs(2)
    flows = wm.propose(hist, query, lang, 1)[:, 0]
    last = fold_views(dyn.generator.encode_history(hist))[:, -1:]
    target = torch.randn(2, SHAPES["horizon"], SHAPES["views"], *dyn.generator.latent_shape)
    clean = fold_views(target) - last

    def predict_clean(noisy, *args, **kwargs):
        return torch.cat([clean, -torch.ones_like(clean)], dim=2)

    dyn.denoiser.forward = predict_clean
    out = wm.imagine_latents(hist, flows, lang, generators_from_seeds(torch.arange(2)))
    assert out.shape == target.shape and torch.allclose(out, target, atol=1e-4)


def test_a_flow_warp_dynamics_module_plans_with_one_history_encoding():
    """A ``residual`` flow-warp DiT at initialisation (AdaLN-Zero output 0, x0-prediction) imagines each
    candidate's last history latent warped by its own flow; the A candidates share one history encoding."""
    dyn = tiny_dynamics(flow_warp="residual", prediction_type="sample")
    wm = FlipWorldModel(
        StandInAction(SHAPES["horizon"]), dyn, StandInValue(SHAPES["embedding_dim"]), num_inference_steps=2
    )
    hist, query, lang = _inputs(2)
    flows = wm.propose(hist, query, lang, 3).flatten(0, 1)  # 6 candidates, 3 per history row
    index = torch.arange(2).repeat_interleave(3)
    encoded = []
    orig = dyn.generator.encode_history
    dyn.generator.encode_history = lambda pixels: encoded.append(pixels.shape[0]) or orig(pixels)
    out = wm.imagine_latents(hist, flows, lang, history_index=index)
    assert encoded == [2]
    hist_latents = fold_views(orig(hist)[index])
    pts = fold_views(flows, time_dim=False)
    size = SHAPES["image_size"]
    vis = fold_views(visible_from_flow(flows, size, size), time_dim=False)
    warped = dyn.denoiser.warp_last_frame(hist_latents, pts, vis)
    assert torch.allclose(fold_views(out), warped, atol=1e-5)
    assert not torch.allclose(warped, hist_latents[:, -1:].expand_as(warped), atol=1e-3)  # the flows move


def test_ddpm_is_the_dynamics_modules_sampler_and_seeded():
    dyn = tiny_dynamics(learn_sigma=True)
    for p in dyn.denoiser.final.parameters():  # off AdaLN-Zero's zero output
        torch.nn.init.normal_(p, std=0.05, generator=torch.Generator().manual_seed(1))
    wm = FlipWorldModel(
        StandInAction(SHAPES["horizon"]), dyn, StandInValue(SHAPES["embedding_dim"]), sampler="ddpm"
    )
    hist, query, lang = _inputs(2)
    flows = wm.propose(hist, query, lang, 1)[:, 0]
    seeds = torch.tensor([3, 4])
    a = wm.imagine_latents(hist, flows, lang, generators_from_seeds(seeds))
    b = wm.imagine_latents(hist, flows, lang, generators_from_seeds(seeds))
    c = wm.imagine_latents(hist, flows, lang, generators_from_seeds(seeds + 1))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    td = TensorDict(
        {
            HISTORY_PIXELS: hist,
            LANGUAGE_EMBEDDING: lang,
            FLOW_POINTS: flows,
            FLOW_VISIBLE: visible_from_flow(flows, SHAPES["image_size"], SHAPES["image_size"]),
        },
        batch_size=[2],
    )
    own = dyn.generate(td, wm.num_inference_steps, generators_from_seeds(seeds), sampler="ddpm")
    assert torch.equal(a, own[PRED_FUTURE_LATENTS])
    clip = wm.imagine(hist, flows, lang, generators_from_seeds(seeds))
    assert clip.shape == (2, SHAPES["horizon"], SHAPES["views"], 3, 16, 16) and clip.dtype == torch.uint8
