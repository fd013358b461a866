"""FlowCVAE / FlowDiffusion: shapes for 1 and 2 views, z-dependence, scale/direction constraints, inputs."""

from __future__ import annotations

import pytest
import torch

from flip_rl.config import ActionConfig
from flip_rl.data.schema import FLOW_POINTS, HISTORY_PIXELS
from flip_rl.errors import InputError
from flip_rl.modules.action import (
    PRED_DIRECTION,
    PRED_POINTS,
    PRED_SCALE,
    VARIANTS,
    ActionShapes,
    FlowCVAE,
    FlowDiffusion,
    PretrainedActionModule,
    action_module_class,
    make_action_module,
    rebuild_flow,
    reparameterize,
    scale_direction_from_points,
)
from flip_rl.modules.action_diffusion import flow_to_sample, sample_to_flow
from flip_rl.testing.samples import make_synthetic_sample

torch.set_num_threads(1)
B, H, L, GRID, E, S = 3, 2, 4, 4, 16, 32
K = GRID * GRID


def _cfg(variant: str) -> ActionConfig:
    return ActionConfig(
        variant=variant, hidden=32, enc_layers=1, dec_layers=1, heads=2, diffusion_inference_steps=3
    )


def _module(variant: str, views: int):
    torch.manual_seed(0)
    return make_action_module(_cfg(variant), ActionShapes(history=H, horizon=L, views=views, embedding_dim=E))


def _batch(views: int):
    return make_synthetic_sample(
        B, history=H, horizon=L, views=views, image_size=S, grid=GRID, embedding_dim=E
    )


@pytest.mark.parametrize("variant", ["cvae", "abs", "noaux", "diffusion"])
@pytest.mark.parametrize("views", [1, 2])
def test_output_shapes(variant: str, views: int) -> None:
    module, td = _module(variant, views), _batch(views)
    out = module(td.clone())
    assert out[PRED_POINTS].shape == (B, views, L, K, 2)
    assert out[PRED_SCALE].shape == (B, views, L - 1, K)
    assert out[PRED_DIRECTION].shape == (B, views, L - 1, K, 2)
    assert module.generate(td, 5).shape == (B, 5, views, L, K, 2)


@pytest.mark.parametrize("variant", ["cvae", "noaux", "diffusion", "abs"])
def test_first_step_is_the_query_grid_and_flow_is_cumulative(variant: str) -> None:
    module, td = _module(variant, 2), _batch(2)
    out = module(td.clone())
    points, scale, direction = out[PRED_POINTS], out[PRED_SCALE], out[PRED_DIRECTION]
    torch.testing.assert_close(points[:, :, 0], td[FLOW_POINTS][:, :, 0])
    torch.testing.assert_close(rebuild_flow(points[:, :, 0], scale, direction), points, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("variant", ["cvae", "diffusion", "abs"])
def test_scales_nonnegative_and_directions_unit(variant: str) -> None:
    module, td = _module(variant, 1), _batch(1)
    out = module(td.clone())
    assert (out[PRED_SCALE] >= 0).all()
    torch.testing.assert_close(
        out[PRED_DIRECTION].norm(dim=-1), torch.ones(B, 1, L - 1, K), atol=1e-5, rtol=0
    )


@pytest.mark.parametrize("variant", ["cvae", "diffusion"])
def test_different_latents_give_different_flows(variant: str) -> None:
    module, td = _module(variant, 1), _batch(1)
    flows = module.generate(td, 4, generator=torch.Generator().manual_seed(0))
    # the untrained CVAE starts near-static (tiny scales), so compare step directions across samples
    _, direction = scale_direction_from_points(flows.flatten(0, 1))
    direction = direction.view(B, 4, *direction.shape[1:])
    spread = (direction - direction.mean(dim=1, keepdim=True)).norm(dim=-1).mean(dim=(0, 2, 3, 4))
    assert (spread > 1e-2).all(), spread
    assert (flows[:, 0] - flows[:, 1]).abs().max() > 1e-4
    again = module.generate(td, 4, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(flows, again)


def test_cvae_decode_depends_on_z_and_context_is_reusable() -> None:
    module, td = _module("cvae", 2), _batch(2)
    assert isinstance(module, FlowCVAE)
    ctx = module.encode_context(td)
    z1, z2 = torch.zeros(B, module.cfg.latent_dim), torch.ones(B, module.cfg.latent_dim)
    a, b = module.decode(ctx, z1).points, module.decode(ctx, z2).points
    assert not torch.allclose(a, b)
    # generate == encode once, repeat, decode the same latents
    g = torch.Generator().manual_seed(3)
    flows = module.generate(td, 2, generator=g)
    z = module.sample_prior(2 * B, generator=torch.Generator().manual_seed(3))
    manual = module.decode(ctx.repeat(2), z).points.view(B, 2, *a.shape[1:])
    torch.testing.assert_close(flows, manual)


def test_inference_needs_only_the_query_points() -> None:
    module, td = _module("cvae", 1), _batch(1)
    query_only = td.clone()
    query_only.set(FLOW_POINTS, td[FLOW_POINTS][:, :, :1].clone())
    g = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    torch.testing.assert_close(module.generate(query_only, 2, g()), module.generate(td, 2, g()))


def test_bad_inputs_are_named() -> None:
    module, td = _module("cvae", 1), _batch(1)
    bad = td.clone()
    bad.set(HISTORY_PIXELS, td[HISTORY_PIXELS].float())
    with pytest.raises(InputError, match="history"):
        module(bad)
    with pytest.raises(InputError, match="V=1"):
        module(_batch(2))
    with pytest.raises(InputError, match="variant"):
        make_action_module(ActionConfig(variant="gan"), ActionShapes(H, L, 1, E))


def test_diffusion_sample_round_trip() -> None:
    td = _batch(2)
    points = td[FLOW_POINTS]
    sample = flow_to_sample(points, unit_px=1.6, min_px=1e-3)
    rebuilt = sample_to_flow(sample, points[:, :, 0], unit_px=1.6).points
    torch.testing.assert_close(rebuilt, points, atol=1e-4, rtol=0)


def test_reparameterize_uses_std_exp_half_logvar() -> None:
    torch.manual_seed(0)
    mu, logvar = torch.full((20000, 2), 3.0), torch.full((20000, 2), 2 * torch.log(torch.tensor(0.5)))
    z = reparameterize(mu, logvar)
    assert abs(z.mean().item() - 3.0) < 0.02
    assert abs(z.std().item() - 0.5) < 0.02  # exp(logvar) would give 0.25


def test_paper_sizes_are_valid_configs() -> None:
    from flip_rl.config import ACTION_SIZES, load_config

    paper = load_config("paper")
    assert (paper.action.hidden, paper.action.enc_layers, paper.action.dec_layers) == (768, 6, 8)
    for overrides in ACTION_SIZES.values():
        cfg = load_config("paper", [f"action.{k}={v}" for k, v in overrides.items()]).action
        assert cfg.hidden % cfg.heads == 0
    small = load_config("paper", [f"action.{k}={v}" for k, v in ACTION_SIZES["S"].items()])
    module = make_action_module(small.action, ActionShapes(small.data.history, small.annotate.horizon, 2, E))
    assert 10e6 < sum(p.numel() for p in module.parameters()) < 40e6


def test_each_variant_is_built_by_the_class_registered_for_it() -> None:
    """The shared base (action_base) builds any variant without importing the variants' modules: each
    class registers the variants it names; make_action_module and the loader read that table."""
    assert {v: action_module_class(v) for v in VARIANTS} == {
        "cvae": FlowCVAE,
        "abs": FlowCVAE,
        "noaux": FlowCVAE,
        "diffusion": FlowDiffusion,
    }
    for variant in VARIANTS:
        assert type(_module(variant, 1)) is action_module_class(variant)
    with pytest.raises(InputError, match="action.variant='vae'"):
        action_module_class("vae")
    with pytest.raises(TypeError, match="built by"):
        type("Another", (PretrainedActionModule,), {"variants": ("cvae",)})
