import pytest
import torch

from flip_rl.config import AutoencoderConfig, DynamicsConfig
from flip_rl.data.schema import FUTURE_PIXELS
from flip_rl.errors import InputError
from flip_rl.metrics.video import psnr
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import (
    FUTURE_LATENTS,
    HISTORY_LATENTS,
    PRED_FUTURE_PIXELS,
    FlowConditionedVideoDiT,
)
from flip_rl.objectives.dynamics import DynamicsLoss, make_noise_scheduler
from flip_rl.testing.samples import make_synthetic_sample

S, H, L, E = 32, 2, 4, 16


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def make(views=2, kind="kl", **kw):
    torch.manual_seed(0)
    ae = LatentAutoencoder(AutoencoderConfig(kind=kind, block_out_channels=[8, 8], norm_num_groups=4), S)
    kw = {"hidden": 32, "depth": 2, "heads": 2, "patch_size": 4 if kind == "kl" else 8, **kw}
    cfg = DynamicsConfig(**kw)
    m = FlowConditionedVideoDiT(cfg, ae, image_size=S, views=views, history=H, horizon=L, embedding_dim=E)
    return m, DynamicsLoss(m, cfg)


def sample(b=3, views=2, future=6):
    return make_synthetic_sample(
        b, history=H, horizon=L, future=future, views=views, image_size=S, grid=4, embedding_dim=E
    )


@pytest.mark.parametrize("learn_sigma", [False, True])
def test_loss_terms_and_gradients(learn_sigma):
    m, loss = make(learn_sigma=learn_sigma)
    out = loss(sample())
    keys = {"loss_diffusion"} | ({"loss_vlb"} if learn_sigma else set())
    assert keys <= set(out.keys()) and all(torch.isfinite(out[k]) for k in keys)
    sum(out[k] for k in keys).backward()
    # zero-init output layer gets a gradient first; the frozen autoencoder none
    assert m.denoiser.final.linear.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in m.autoencoder.parameters())


def test_pixels_and_precomputed_latents_give_the_same_loss_and_only_future_is_noised():
    m, loss = make()
    td = sample()
    g = m.generator
    cached = td.clone()
    cached[HISTORY_LATENTS] = g.autoencoder.encode_frames(td["history", "pixels"])
    cached[FUTURE_LATENTS] = g.autoencoder.encode_frames(td[FUTURE_PIXELS])
    noised = []
    orig = loss.noise_scheduler.add_noise
    loss.noise_scheduler.add_noise = lambda x, n, t: noised.append(x.shape) or orig(x, n, t)
    torch.manual_seed(5)
    a = loss(td)["loss_diffusion"]
    torch.manual_seed(5)
    b = loss(cached)["loss_diffusion"]
    assert torch.allclose(a, b)
    assert noised == [(3 * 2, L, 4, 16, 16)] * 2  # the L future frames (of F=6) of each view, no history


def test_noise_scheduler_config_and_bad_prediction_type():
    s = make_noise_scheduler(DynamicsConfig(num_train_timesteps=100))
    assert s.config.num_train_timesteps == 100 and s.config.prediction_type == "v_prediction"
    with pytest.raises(InputError, match="prediction_type"):
        make_noise_scheduler(DynamicsConfig(prediction_type="x"))
    _, loss = make()
    bad = sample(future=2)
    with pytest.raises(InputError, match="F >= 4"):
        loss(bad)


def test_dit_overfits_a_tiny_batch():
    """Training on one tiny batch (16 px, pixel latents) raises the PSNR of the generated clips (10 DDIM
    steps) well above the untrained model's and above the copy-the-last-frame baseline (~18 dB)."""
    torch.manual_seed(0)
    size = 16
    ae = LatentAutoencoder(AutoencoderConfig(kind="pixel"), size)
    cfg = DynamicsConfig(hidden=64, depth=2, heads=4, patch_size=4, cond_drop_prob=0.0)
    m = FlowConditionedVideoDiT(cfg, ae, image_size=size, views=1, history=H, horizon=L, embedding_dim=E)
    loss = DynamicsLoss(m, cfg)
    td = make_synthetic_sample(2, history=H, horizon=L, views=1, image_size=size, grid=4, embedding_dim=E)
    ae.fit_scale([td["history", "pixels"]])
    target = td[FUTURE_PIXELS]

    def quality() -> float:
        gens = [torch.Generator().manual_seed(i) for i in range(2)]
        return float(psnr(m.generate(td.clone(), 10, generator=gens)[PRED_FUTURE_PIXELS], target).mean())

    copy = float(psnr(td["history", "pixels"][:, -1:].expand_as(target), target).mean())
    before = quality()
    opt = torch.optim.AdamW([p for p in loss.parameters() if p.requires_grad], lr=2e-3)
    torch.manual_seed(0)
    for _ in range(450):
        out = loss(td)["loss_diffusion"]
        opt.zero_grad()
        out.backward()
        opt.step()
    after = quality()
    assert after > before + 8 and after > copy + 3, (before, after, copy)


def test_residual_target_is_the_change_from_the_last_history_frame():
    m, loss = make(residual=True)
    td = sample()
    g = m.generator
    seen = []
    orig = loss.noise_scheduler.add_noise
    loss.noise_scheduler.add_noise = lambda x, n, t: seen.append(x.clone()) or orig(x, n, t)
    loss(td)
    hist = g.autoencoder.encode_frames(td["history", "pixels"])
    fut = g.autoencoder.encode_frames(td[FUTURE_PIXELS][:, :L])
    from flip_rl.modules.dynamics import fold_views

    assert torch.allclose(seen[0], fold_views(fut) - fold_views(hist)[:, -1:], atol=1e-6)


@pytest.mark.parametrize("flow_warp", ["condition", "residual"])
def test_flow_warp_gradients_reach_the_patch_embeddings_warp_channels(flow_warp):
    m, loss = make(flow_warp=flow_warp)
    with torch.no_grad():  # off AdaLN-Zero's zero output, so the gradient reaches the input layer
        for name, p in m.denoiser.named_parameters():
            if "ada" in name or "final.linear" in name:
                p.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
    loss(sample())["loss_diffusion"].backward()
    grad = m.denoiser.patch.proj.weight.grad
    assert grad.shape[1] == 8 and grad[:, 4:].abs().sum() > 0 and grad[:, :4].abs().sum() > 0


def test_flow_warp_residual_target_is_the_change_from_the_warped_last_frame():
    from flip_rl.modules.dynamics import fold_views

    m, loss = make(flow_warp="residual", cond_drop_prob=0.5)
    td = sample()
    g = m.generator
    seen, drops = [], []
    orig = loss.noise_scheduler.add_noise
    loss.noise_scheduler.add_noise = lambda x, n, t: seen.append(x.clone()) or orig(x, n, t)
    orig_forward = m.denoiser.forward
    m.denoiser.forward = lambda *a, **kw: drops.append(a[7]) or orig_forward(*a, **kw)
    torch.manual_seed(2)
    loss(td)
    hist = fold_views(g.autoencoder.encode_frames(td["history", "pixels"]))
    fut = fold_views(g.autoencoder.encode_frames(td[FUTURE_PIXELS][:, :L]))
    pts = fold_views(td["flow", "points"], time_dim=False)
    vis = fold_views(td["flow", "visible"], time_dim=False)
    drop = drops[0]
    assert drop.any() and not drop.all()  # (seeded) both kinds of rows
    warped = m.denoiser.warp_last_frame(hist, pts, vis)
    base = torch.where(drop[:, None, None, None, None], hist[:, -1:], warped)
    assert torch.allclose(seen[0], fut - base, atol=1e-6)
    assert not torch.allclose(seen[0], fut - hist[:, -1:], atol=1e-3)  # the flow moved something
