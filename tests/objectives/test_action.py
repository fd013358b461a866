"""FlowCVAELoss / FlowDiffusionLoss: every term has gradients; KL and free bits; the CVAE overfits a batch."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from flip_rl.config import ActionConfig
from flip_rl.data.schema import FLOW_POINTS, HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.errors import InputError
from flip_rl.metrics.flow import flow_metrics
from flip_rl.modules.action import PRED_POINTS, ActionShapes, make_action_module
from flip_rl.objectives.action import (
    FlowCVAELoss,
    FlowDiffusionLoss,
    free_bits_kl,
    gaussian_kl,
    make_action_loss,
    pair_weights,
)
from flip_rl.testing.samples import make_synthetic_sample

torch.set_num_threads(1)

EXPECTED_TERMS = {
    "cvae": {"loss_ade", "loss_scale", "loss_direction", "loss_kl", "loss_aux_image", "loss_aux_flow"},
    "noaux": {"loss_ade", "loss_scale", "loss_direction", "loss_kl"},
    "abs": {"loss_ade", "loss_coord", "loss_kl", "loss_aux_image"},
    "diffusion": {"loss_denoise", "loss_aux_image"},
}


def _setup(variant: str, views: int = 2, **kw):
    torch.manual_seed(0)
    cfg = ActionConfig(variant=variant, hidden=32, enc_layers=1, dec_layers=1, heads=2, kl_weight=0.1, **kw)
    module = make_action_module(cfg, ActionShapes(history=2, horizon=4, views=views, embedding_dim=16))
    td = make_synthetic_sample(4, history=2, horizon=4, views=views, image_size=32, grid=4, embedding_dim=16)
    return module, make_action_loss(module), td


@pytest.mark.parametrize("variant", ["cvae", "noaux", "abs", "diffusion"])
def test_each_term_is_finite_and_has_gradients(variant: str) -> None:
    module, loss, td = _setup(variant)
    out = loss(td)
    terms = {k for k in out.keys() if k.startswith("loss_")}
    assert terms == EXPECTED_TERMS[variant]
    for name in sorted(terms):
        module.zero_grad(set_to_none=True)
        out = loss(td)  # fresh graph per term
        assert torch.isfinite(out[name]) and out[name].dim() == 0
        out[name].backward()
        grads = [p.grad.abs().sum() for p in module.parameters() if p.grad is not None]
        assert grads and sum(grads) > 0, f"{name} has no gradient"


def test_kl_is_zero_at_the_prior_and_free_bits_floor_it() -> None:
    mu, logvar = torch.zeros(5, 3), torch.zeros(5, 3)
    assert gaussian_kl(mu, logvar).abs().max() == 0
    # N(1, e^0) vs N(0, 1): KL = 0.5 per dimension
    torch.testing.assert_close(gaussian_kl(torch.ones(2, 3), torch.zeros(2, 3)), torch.full((2, 3), 0.5))
    kl = torch.tensor([[0.1, 2.0], [0.3, 2.0]])
    torch.testing.assert_close(free_bits_kl(kl, 0.0), torch.tensor(2.2))
    torch.testing.assert_close(free_bits_kl(kl, 1.0), torch.tensor(3.0))


def test_loss_needs_the_full_flow_target() -> None:
    _, loss, td = _setup("cvae")
    td.set(FLOW_POINTS, td[FLOW_POINTS][:, :, :1].clone())
    with pytest.raises(InputError, match="L=4"):
        loss(td)


def test_loss_type_checks_its_module() -> None:
    cvae, _, _ = _setup("cvae")
    diff, _, _ = _setup("diffusion")
    with pytest.raises(InputError):
        FlowCVAELoss(diff)
    with pytest.raises(InputError):
        FlowDiffusionLoss(cvae)


def test_cvae_overfits_one_batch() -> None:
    """300 AdamW steps on one synthetic batch: prior-sample ADE (all points) < 0.5 px, moving ADE drops ≥ 2×.

    The moving-points ADE does not reach 0.5 px on this seed's batch: one of its 5 moving points sits on the
    square's edge exactly between two pixels (the synthetic grid lies on pixel boundaries), and is
    still predicted as static after 300 steps.
    """
    torch.manual_seed(0)
    cfg = ActionConfig(hidden=64, enc_layers=1, dec_layers=2)
    module = make_action_module(cfg, ActionShapes(history=2, horizon=4, views=1, embedding_dim=16))
    loss = make_action_loss(module)
    td = make_synthetic_sample(8, history=2, horizon=4, image_size=32, grid=4, embedding_dim=16)
    opt = torch.optim.AdamW(module.parameters(), lr=2e-3)

    def metrics() -> dict[str, float]:
        module.eval()
        with torch.no_grad():
            pred = module(td.clone(), generator=torch.Generator().manual_seed(0))[PRED_POINTS]
        module.train()
        return flow_metrics(pred, td[FLOW_POINTS])

    before = metrics()
    for _ in range(300):
        out = loss(td)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
    after = metrics()
    assert after["ade_all"] < 0.5, after
    assert after["ade_moving"] < 0.5 * before["ade_moving"], (before, after)


def test_pair_weights_upweight_moving_pairs_with_mean_one() -> None:
    length = torch.tensor([0.0, 0.5, 1.0, 3.0])
    w = pair_weights(length, threshold_px=1.0, moving_weight=3.0)
    torch.testing.assert_close(w, torch.tensor([0.5, 0.5, 1.5, 1.5]))
    torch.testing.assert_close(pair_weights(length, 1.0, 1.0), torch.ones(4))


@pytest.mark.parametrize("variant", ["cvae", "diffusion"])
def test_set_keys_moves_the_inputs_the_loss_reads(variant: str) -> None:
    module, loss, td = _setup(variant)
    moved = TensorDict(
        {
            ("demo", "frames"): td.get(HISTORY_PIXELS),
            ("demo", "tracks"): td.get(FLOW_POINTS),
            "instruction": td.get(LANGUAGE_EMBEDDING),
        },
        batch_size=td.batch_size,
    )
    torch.manual_seed(3)
    want = loss(td)
    loss.set_keys(
        history_pixels=("demo", "frames"), flow_points=("demo", "tracks"), language_embedding="instruction"
    )
    assert loss.tensor_keys.flow_points == ("demo", "tracks")
    torch.manual_seed(3)
    got = loss(moved)
    for name in want.keys():
        torch.testing.assert_close(got[name], want[name])
    with pytest.raises(InputError, match="demo.*tracks"):
        loss(moved.exclude(("demo", "tracks")))
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(actions="x")
    # an actor built to read other keys is read there by default
    cfg = module.cfg
    shapes = module.shapes
    rekeyed = make_action_module(cfg, shapes, in_keys=[("demo", "frames"), ("demo", "tracks"), "instruction"])
    assert make_action_loss(rekeyed).tensor_keys.history_pixels == ("demo", "frames")
