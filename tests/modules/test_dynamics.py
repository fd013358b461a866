import pytest
import torch
from tensordict.nn import TensorDictModule

from flip_rl.config import AutoencoderConfig, DynamicsConfig
from flip_rl.data.schema import FLOW_POINTS, HISTORY_PIXELS
from flip_rl.errors import InputError
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.blocks import AdaLNZeroBlock
from flip_rl.modules.dynamics import (
    HISTORY_LATENTS,
    PRED_FUTURE_LATENTS,
    PRED_FUTURE_PIXELS,
    SAMPLERS,
    FlowConditionedVideoDiT,
    fold_views,
    make_sampling_scheduler,
    unfold_views,
)
from flip_rl.testing.samples import make_synthetic_sample

S, H, L, V, E = 32, 2, 4, 2, 16


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def make(variant="flip", kind="kl", **kw) -> FlowConditionedVideoDiT:
    torch.manual_seed(0)
    ae = LatentAutoencoder(AutoencoderConfig(kind=kind, block_out_channels=[8, 8], norm_num_groups=4), S)
    kw = {"hidden": 32, "depth": 2, "heads": 2, "patch_size": 4 if kind == "kl" else 8, **kw}
    cfg = DynamicsConfig(variant=variant, **kw)
    return FlowConditionedVideoDiT(cfg, ae, image_size=S, views=V, history=H, horizon=L, embedding_dim=E)


def sample(b=3, seed=0):
    return make_synthetic_sample(
        b,
        history=H,
        horizon=L,
        views=V,
        image_size=S,
        grid=4,
        embedding_dim=E,
        generator=torch.Generator().manual_seed(seed),
    )


def randomise(module: FlowConditionedVideoDiT) -> None:
    """Move the zero-initialised AdaLN-Zero parameters off zero so every branch has an effect."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in module.denoiser.named_parameters():
            if "ada" in name or "final.linear" in name or "cross_gate" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)


def test_is_a_tensordict_module_with_the_contract_keys_and_shapes():
    m = make()
    assert isinstance(m, TensorDictModule)
    td = m(sample())
    assert td[PRED_FUTURE_PIXELS].shape == (3, L, V, 3, S, S) and td[PRED_FUTURE_PIXELS].dtype == torch.uint8
    assert td[PRED_FUTURE_LATENTS].shape == (3, L, V, 4, 16, 16)
    # the input history is untouched
    assert torch.equal(td[HISTORY_PIXELS], sample()[HISTORY_PIXELS])


def test_fold_unfold_views_round_trip():
    x = torch.randn(2, 5, 3, 4)
    assert torch.equal(unfold_views(fold_views(x), 3), x)
    assert torch.equal(fold_views(x)[1 * 3 + 2], x[1, :, 2])


def test_adaln_zero_blocks_start_as_identity_and_the_untrained_output_is_zero():
    m = make()
    d = m.denoiser
    x = torch.randn(5, 7, 32)
    c = torch.randn(5, 32)
    ctx = torch.randn(5, 3, 32)
    for block in d.blocks:
        assert isinstance(block, AdaLNZeroBlock)
        out = block(x, c, ctx if block.cross is not None else None)
        assert torch.equal(out, x)
    td = sample()
    hist = fold_views(m.encode_history(td))
    noisy = torch.randn(3 * V, L, 4, 16, 16)
    pts = fold_views(td[FLOW_POINTS], time_dim=False)
    vis = fold_views(td["flow", "visible"], time_dim=False)
    out = d(
        noisy,
        hist,
        torch.full((3 * V,), 500),
        td["language_embedding"].repeat_interleave(V, 0),
        torch.arange(V).repeat(3),
        pts,
        vis,
    )
    assert out.shape == noisy.shape and torch.equal(out, torch.zeros_like(out))


def test_spatial_and_temporal_blocks_alternate_and_only_flip_cross_attends():
    flip, sc, noflow = make("flip", depth=4), make("sc", depth=4), make("noflow", depth=4)
    assert [b.cross is not None for b in flip.denoiser.blocks] == [True, False, True, False]
    assert all(b.cross is None for b in sc.denoiser.blocks + noflow.denoiser.blocks)
    assert noflow.denoiser.flow is None and sc.denoiser.flow is not None


@pytest.mark.parametrize("variant,uses_flow", [("flip", True), ("sc", True), ("noflow", False)])
def test_output_depends_on_the_flow_only_when_the_variant_uses_it(variant, uses_flow):
    m = make(variant)
    randomise(m)
    td = sample()
    g = lambda: [torch.Generator().manual_seed(i) for i in range(3)]  # noqa: E731
    a = m.generate(td.clone(), 2, generator=g())[PRED_FUTURE_LATENTS]
    moved = td.clone()
    moved[FLOW_POINTS] = moved[FLOW_POINTS] + torch.linspace(0, 6, L)[None, None, :, None, None]
    b = m.generate(moved, 2, generator=g())[PRED_FUTURE_LATENTS]
    assert (not torch.allclose(a, b, atol=1e-5)) == uses_flow


def test_history_is_kept_clean_during_sampling():
    """Every denoiser call of the sampler sees the same, clean history latents and only the L future frames."""
    m = make()
    randomise(m)
    td = sample()
    clean = fold_views(m.encode_history(td))
    seen = []
    orig = m.denoiser.forward

    def spy(noisy, history, *args, **kw):
        seen.append((noisy.shape, history.clone()))
        return orig(noisy, history, *args, **kw)

    m.denoiser.forward = spy
    m.generate(td, 3)
    assert len(seen) == 3
    for shape, hist in seen:
        assert shape[1] == L and torch.equal(hist, clean)


def test_generate_reuses_a_history_encoding_and_per_row_generators_are_batch_independent():
    m = make()
    randomise(m)
    td = sample()
    enc = m.encode_history(td)
    seeds = [torch.Generator().manual_seed(10 + i) for i in range(3)]
    full = m.generate(td.clone(), 2, generator=seeds)[PRED_FUTURE_LATENTS]
    seeds = [torch.Generator().manual_seed(10 + i) for i in range(3)]
    cached = m.generate(td.clone(), 2, generator=seeds, history_encoding=enc)[PRED_FUTURE_LATENTS]
    assert torch.allclose(full, cached)
    # candidates: rows repeated, with the history encoding indexed, in one call
    idx = torch.tensor([2, 2, 0])
    cand = td[idx].clone()
    cand[HISTORY_LATENTS] = enc[idx]
    out = m.generate(
        cand,
        2,
        generator=[
            torch.Generator().manual_seed(12),
            torch.Generator().manual_seed(12),
            torch.Generator().manual_seed(10),
        ],
    )
    assert torch.allclose(out[PRED_FUTURE_LATENTS][0], full[2], atol=1e-4)
    assert torch.allclose(out[PRED_FUTURE_LATENTS][1], full[2], atol=1e-4)
    assert torch.allclose(out[PRED_FUTURE_LATENTS][2], full[0], atol=1e-4)


def test_guidance_and_dpmsolver_run_and_change_the_sample():
    m = make()
    randomise(m)
    td = sample()
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    base = m.generate(td.clone(), 3, generator=g())[PRED_FUTURE_LATENTS]
    guided = m.generate(td.clone(), 3, generator=g(), guidance_scale=3.0)[PRED_FUTURE_LATENTS]
    dpm = m.generate(td.clone(), 3, generator=g(), sampler="dpmsolver")[PRED_FUTURE_LATENTS]
    assert torch.isfinite(guided).all() and torch.isfinite(dpm).all()
    assert not torch.allclose(base, guided) and not torch.allclose(base, dpm)


def test_pixel_autoencoder_and_learned_sigma_shapes():
    m = make(kind="pixel", learn_sigma=True)
    assert m.denoiser.out_channels == 6
    td = m.generate(sample(2), 2)
    assert td[PRED_FUTURE_PIXELS].shape == (2, L, V, 3, S, S)
    assert td[PRED_FUTURE_LATENTS].shape == (2, L, V, 3, S, S)


def test_bad_inputs_raise_clear_errors():
    m = make()
    td = sample()
    bad = td.clone()
    bad[HISTORY_PIXELS] = bad[HISTORY_PIXELS][:, :1]
    with pytest.raises(InputError, match="history"):
        m.generate(bad, 2)
    bad = td.clone()
    bad[FLOW_POINTS] = bad[FLOW_POINTS][:, :, :2]
    bad["flow", "visible"] = bad["flow", "visible"][:, :, :2]
    with pytest.raises(InputError, match="flow steps"):
        m.generate(bad, 2)
    with pytest.raises(InputError, match="num_inference_steps"):
        m.generate(td.clone(), 0)
    with pytest.raises(InputError, match="variant"):
        make("lvdm")
    with pytest.raises(InputError, match="patch_size"):
        make(patch_size=3)


def test_residual_adds_the_last_history_latent_back():
    """Same weights and noise: the residual model's sample is the absolute model's sample + the last history latent."""
    absolute, residual = make(), make(residual=True)
    randomise(absolute)
    residual.load_state_dict(absolute.state_dict())
    td = sample()
    g = lambda: [torch.Generator().manual_seed(i) for i in range(3)]  # noqa: E731
    a = absolute.generate(td.clone(), 3, generator=g())[PRED_FUTURE_LATENTS]
    r = residual.generate(td.clone(), 3, generator=g())[PRED_FUTURE_LATENTS]
    last = absolute.encode_history(td)[:, -1:]
    assert torch.allclose(r, a + last, atol=1e-5) and not torch.allclose(r, a, atol=1e-2)


def force_clean(module: FlowConditionedVideoDiT, clean: torch.Tensor, variance: float = -1.0) -> None:
    """Make the denoiser predict (v-prediction) the clean diffusion variable ``clean`` N×L×C×h×w (views
    folded) from any noisy input; its variance channels (``learn_sigma``) are set to ``variance``."""
    a_bar = make_sampling_scheduler(module.generator.cfg, "ddpm").alphas_cumprod

    def forward(noisy, history, timesteps, *args, **kwargs):
        a = a_bar[timesteps].view(-1, 1, 1, 1, 1)
        x0 = clean.repeat(noisy.shape[0] // clean.shape[0], 1, 1, 1, 1)  # guidance doubles the batch
        eps = (noisy - a.sqrt() * x0) / (1 - a).sqrt()
        out = a.sqrt() * eps - (1 - a).sqrt() * x0
        if module.denoiser.learn_sigma:
            out = torch.cat([out, torch.full_like(out, variance)], dim=2)
        return out

    module.denoiser.forward = forward


def latents(module: FlowConditionedVideoDiT, b: int = 3, seed: int = 3) -> torch.Tensor:
    """Random future latents B×L×V×C×h×w of the module's shape."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, L, V, *module.generator.latent_shape, generator=g)


@pytest.mark.parametrize("learn_sigma", [False, True])
@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("sampler", SAMPLERS)
def test_every_sampler_returns_the_clean_sample_the_denoiser_predicts(sampler, residual, learn_sigma):
    """A denoiser that always predicts one clean sample: every sampler returns it, in the future-latent
    space (``finish_sample`` adds the last history latent back under ``residual``), guided or not."""
    m = make(residual=residual, learn_sigma=learn_sigma)
    td = sample()
    target = latents(m)
    clean = fold_views(target)
    if residual:
        clean = clean - fold_views(m.encode_history(td))[:, -1:]
    force_clean(m, clean)
    for scale in (1.0, 2.0):
        gens = [torch.Generator().manual_seed(i) for i in range(3)]
        out = m.generate(td.clone(), 4, generator=gens, guidance_scale=scale, sampler=sampler)
        assert out[PRED_FUTURE_LATENTS].shape == target.shape
        assert torch.allclose(out[PRED_FUTURE_LATENTS], target, atol=1e-4)


def test_ddpm_draws_its_noise_with_the_learned_variance():
    """The last DDPM step (to alpha_bar = 1) adds exactly sigma·z: the variance output at the max end of
    the learned range (+1: log beta_t) gives sigma = sqrt(beta_t), at the min end (-1: the posterior
    variance, 0 here) none; the fixed-variance model draws like the min end."""
    m = make(learn_sigma=True)
    td = sample()
    target = latents(m)
    steps = 2
    sched = make_sampling_scheduler(m.generator.cfg, "ddpm")
    sched.set_timesteps(steps)
    last_beta = 1 - sched.alphas_cumprod[sched.timesteps[-1]]  # alpha_bar_prev = 1
    dev = {}
    for variance in (-1.0, 1.0):
        force_clean(m, fold_views(target), variance)
        out = m.generate(td.clone(), steps, generator=torch.Generator().manual_seed(0), sampler="ddpm")
        dev[variance] = out[PRED_FUTURE_LATENTS] - target
    assert dev[-1.0].abs().max() < 1e-4
    assert abs(dev[1.0].std() / last_beta.sqrt() - 1) < 0.05
    fixed = make(learn_sigma=False)
    force_clean(fixed, fold_views(target))
    out = fixed.generate(td.clone(), steps, generator=torch.Generator().manual_seed(0), sampler="ddpm")
    assert (out[PRED_FUTURE_LATENTS] - target).abs().max() < 1e-4


def test_only_ddpm_reads_the_variance_channels():
    """DDIM and DPM-Solver use the mean half of a learned-variance output; DDPM also the variance half."""
    m = make(learn_sigma=True)
    randomise(m)
    td = sample()
    orig = m.denoiser.forward
    shift = {"value": 0.0}

    def shifted(*args, **kwargs):
        out = orig(*args, **kwargs).clone()
        out[:, :, out.shape[2] // 2 :] += shift["value"]
        return out

    m.denoiser.forward = shifted
    for sampler in SAMPLERS:
        runs = []
        for value in (0.0, 0.7):
            shift["value"] = value
            gens = [torch.Generator().manual_seed(i) for i in range(3)]
            runs.append(m.generate(td.clone(), 3, generator=gens, sampler=sampler)[PRED_FUTURE_LATENTS])
        assert torch.equal(runs[0], runs[1]) == (sampler != "ddpm")


@pytest.mark.parametrize("learn_sigma", [False, True])
def test_ddpm_is_seeded_per_row_and_batch_independent(learn_sigma):
    m = make(learn_sigma=learn_sigma)
    randomise(m)
    td = sample()
    gens = lambda seeds: [torch.Generator().manual_seed(s) for s in seeds]  # noqa: E731
    a = m.generate(td.clone(), 3, generator=gens([1, 2, 3]), sampler="ddpm")[PRED_FUTURE_LATENTS]
    b = m.generate(td.clone(), 3, generator=gens([1, 2, 3]), sampler="ddpm")[PRED_FUTURE_LATENTS]
    c = m.generate(td.clone(), 3, generator=gens([1, 2, 4]), sampler="ddpm")[PRED_FUTURE_LATENTS]
    alone = m.generate(td[1:2].clone(), 3, generator=gens([2]), sampler="ddpm")[PRED_FUTURE_LATENTS]
    assert a.shape == (3, L, V, 4, 16, 16) and torch.isfinite(a).all()
    assert torch.equal(a, b) and torch.equal(a[:2], c[:2]) and not torch.allclose(a[2], c[2])
    assert torch.allclose(alone[0], a[1], atol=1e-5)
    one = [
        m.generate(td.clone(), 3, generator=torch.Generator().manual_seed(5), sampler="ddpm")
        for _ in range(2)
    ]
    assert torch.equal(one[0][PRED_FUTURE_LATENTS], one[1][PRED_FUTURE_LATENTS])


def _per_frame_context_forward(d, noisy, history, timesteps, language, view, points, visible, drop):
    """VideoDiT.forward as it was: the flow context repeated for each of the T frames (the reference)."""
    n, length = noisy.shape[:2]
    h = history.shape[1]
    c, context, mask = d.condition(timesteps, language, view, points, visible, drop)
    t_total = h + length
    x = d.patch(torch.cat([history, noisy], dim=1).flatten(0, 1))
    p_tokens, dim = x.shape[1:]
    x = x.view(n, t_total, p_tokens, dim) + d.pos_space[None, None] + d.pos_time[None, :, None]
    for i, block in enumerate(d.blocks):
        if i % 2 == 0:
            ctx = context.repeat_interleave(t_total, dim=0)
            cm = mask.repeat_interleave(t_total, dim=0)
            xs = block(x.reshape(n * t_total, p_tokens, dim), c.repeat_interleave(t_total, dim=0), ctx, cm)
            x = xs.view(n, t_total, p_tokens, dim)
        else:
            xt = x.transpose(1, 2).reshape(n * p_tokens, t_total, dim)
            xt = block(xt, c.repeat_interleave(p_tokens, dim=0))
            x = xt.view(n, p_tokens, t_total, dim).transpose(1, 2)
    out = d.final(x[:, h:].reshape(n, length * p_tokens, dim), c).reshape(n * length, p_tokens, -1)
    from flip_rl.modules.blocks import unpatchify

    _, lh, lw = d.latent_shape
    return unpatchify(out, d.patch_size, d.out_channels, lh, lw).view(n, length, d.out_channels, lh, lw)


def _denoiser_inputs(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    noisy = torch.randn(n, L, 4, 16, 16, generator=g)
    hist = torch.randn(n, H, 4, 16, 16, generator=g)
    ts = torch.randint(1000, (n,), generator=g)
    lang = torch.randn(n, E, generator=g)
    view = torch.arange(n) % V
    pts = torch.rand(n, L, 16, 2, generator=g) * S
    vis = torch.rand(n, L, 16, generator=g) > 0.3
    drop = torch.tensor([False, True, False, False])[:n]  # one row with its flow masked out
    return noisy, hist, ts, lang, view, pts, vis, drop


def test_cross_attention_once_per_clip_matches_the_per_frame_context_with_gradients():
    """Spatial blocks read the flow context once per clip: same outputs and gradients as repeating it per frame."""
    m = make(depth=4, learn_sigma=True)
    randomise(m)
    d = m.denoiser
    inputs = _denoiser_inputs()
    new = d(*inputs)
    d.zero_grad()
    new.square().sum().backward()
    grads = {k: p.grad.clone() for k, p in d.named_parameters() if p.grad is not None}
    d.zero_grad()
    old = _per_frame_context_forward(d, *inputs)
    old.square().sum().backward()
    assert torch.allclose(new, old, atol=1e-5)
    assert any("cross.to_kv" in k for k in grads) and set(grads) == {
        k for k, p in d.named_parameters() if p.grad is not None
    }
    for k, p in d.named_parameters():
        if p.grad is not None:
            assert torch.allclose(grads[k], p.grad, atol=1e-5, rtol=1e-4), k


def test_adaln_block_frames_per_context_equals_a_repeated_context():
    torch.manual_seed(0)
    block = AdaLNZeroBlock(32, 2, 32, cross_attention=True, context_dim=32)
    with torch.no_grad():
        for p in block.parameters():
            p.add_(torch.randn(p.shape) * 0.05)
    b, f, n_tok, m_ctx = 3, 5, 7, 4
    x = torch.randn(b * f, n_tok, 32, requires_grad=True)
    c = torch.randn(b * f, 32)
    ctx = torch.randn(b, m_ctx, 32, requires_grad=True)
    mask = torch.ones(b, m_ctx, dtype=torch.bool)
    mask[1, 1:] = False
    once = block(x, c, ctx, mask, frames_per_context=f)
    gx, gctx = torch.autograd.grad(once.sum(), (x, ctx))
    repeated = block(x, c, ctx.repeat_interleave(f, dim=0), mask.repeat_interleave(f, dim=0))
    rx, rctx = torch.autograd.grad(repeated.sum(), (x, ctx))
    assert torch.allclose(once, repeated, atol=1e-5)
    assert torch.allclose(gx, rx, atol=1e-5) and torch.allclose(gctx, rctx, atol=1e-5)
    with pytest.raises(ValueError, match="frames_per_context"):
        block(x, c, ctx, mask, frames_per_context=4)


def test_denoiser_state_dict_keys_unchanged_and_a_saved_state_loads_to_the_same_outputs():
    m = make(depth=2)
    randomise(m)
    sd = m.denoiser.state_dict()
    block0 = {k.removeprefix("blocks.0.") for k in sd if k.startswith("blocks.0.")}
    assert block0 == {
        "attn.to_q.weight",
        "attn.to_q.bias",
        "attn.to_kv.weight",
        "attn.to_kv.bias",
        "attn.proj.weight",
        "attn.proj.bias",
        "mlp.net.0.weight",
        "mlp.net.0.bias",
        "mlp.net.3.weight",
        "mlp.net.3.bias",
        "ada.linear.weight",
        "ada.linear.bias",
        "norm_cross.weight",
        "norm_cross.bias",
        "cross.to_q.weight",
        "cross.to_q.bias",
        "cross.to_kv.weight",
        "cross.to_kv.bias",
        "cross.proj.weight",
        "cross.proj.bias",
        "cross_gate",
    }
    fresh = make(depth=2)
    fresh.denoiser.load_state_dict(sd, strict=True)
    inputs = _denoiser_inputs()
    with torch.no_grad():
        assert torch.allclose(
            fresh.denoiser(*inputs), _per_frame_context_forward(m.denoiser, *inputs), atol=1e-5
        )


# -- flow_warp ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "variant,flow_warp", [("flip", "condition"), ("flip", "residual"), ("sc", "residual")]
)
def test_flow_warp_forward_and_sample_shapes(variant, flow_warp):
    m = make(variant, flow_warp=flow_warp)
    randomise(m)
    d = m.denoiser
    assert d.patch.proj.in_channels == 2 * 4 and make().denoiser.patch.proj.in_channels == 4
    td = sample()
    hist = fold_views(m.encode_history(td))
    pts = fold_views(td[FLOW_POINTS], time_dim=False)
    vis = fold_views(td["flow", "visible"], time_dim=False)
    warped = d.warp_last_frame(hist, pts, vis)
    assert warped.shape == (3 * V, L, 4, 16, 16)
    args = (torch.randn(3 * V, L, 4, 16, 16), hist, torch.full((3 * V,), 500))
    args += (td["language_embedding"].repeat_interleave(V, 0), torch.arange(V).repeat(3), pts, vis)
    out = d(*args)
    assert out.shape == (3 * V, L, 4, 16, 16)
    assert torch.equal(out, d(*args, warped=warped))  # the default warp is warp_last_frame's
    out = m.generate(sample(), 2, generator=[torch.Generator().manual_seed(i) for i in range(3)])
    assert out[PRED_FUTURE_LATENTS].shape == (3, L, V, 4, 16, 16)
    assert out[PRED_FUTURE_PIXELS].shape == (3, L, V, 3, S, S)


def test_flow_warp_dropped_rows_read_the_unwarped_last_latent():
    m = make(flow_warp="condition")
    td = sample()
    hist = fold_views(m.encode_history(td))
    pts = fold_views(td[FLOW_POINTS], time_dim=False)
    vis = fold_views(td["flow", "visible"], time_dim=False)
    drop = torch.tensor([True, False] * 3)
    warped = m.denoiser.warp_last_frame(hist, pts, vis, drop)
    assert torch.equal(warped[drop], hist[drop][:, -1:].expand(-1, L, -1, -1, -1))
    assert torch.equal(warped[~drop], m.denoiser.warp_last_frame(hist, pts, vis)[~drop])


def test_flow_warp_rejects_bad_settings():
    with pytest.raises(InputError, match="flow_warp"):
        make(flow_warp="forward")
    with pytest.raises(InputError, match="noflow"):
        make("noflow", flow_warp="condition")
    with pytest.raises(InputError, match="residual=false"):
        make(flow_warp="residual", residual=True)


def shifted_clip(b: int = 2, size: int = 16, length: int = L):
    """A textured frame moving right by 1 px/frame in view 0 and down by 2 px/frame in view 1 (edges
    replicated), with exact tracks of a 4×4 grid: B×H×V history, B×L×V future pixels, B×V×L×K flows."""
    g = torch.Generator().manual_seed(0)
    coarse = torch.randint(0, 256, (b, 1, 3, 4, 4), generator=g).float()
    base = torch.nn.functional.interpolate(coarse.flatten(0, 1), size=(size, size), mode="bilinear")
    base = base.view(b, 3, size, size)
    idx = torch.arange(size)
    moves = torch.tensor([[1.0, 0.0], [0.0, 2.0]])  # per view (u, v) px / frame

    def frame(step: int, view: int) -> torch.Tensor:  # the last history frame moved by `step` frames
        du, dv = (moves[view] * step).long().tolist()
        cols, rows = (idx - du).clamp(0, size - 1), (idx - dv).clamp(0, size - 1)
        return base[:, :, rows][:, :, :, cols]

    to_u8 = lambda x: x.round().clamp(0, 255).to(torch.uint8)  # noqa: E731
    history = torch.stack([torch.stack([frame(s, v) for v in range(V)], 1) for s in range(1 - H, 1)], 1)
    future = torch.stack([torch.stack([frame(s, v) for v in range(V)], 1) for s in range(1, length + 1)], 1)
    grid = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="xy"), -1)
    grid = (grid.reshape(16, 2) + 0.5) * (size / 4)
    steps = torch.arange(length, dtype=torch.float32)
    points = grid[None, None] + steps[None, :, None, None] * moves[:, None, None, :]  # V×L×K×2
    points = points[None].expand(b, -1, -1, -1, -1).clone()
    visible = torch.ones(points.shape[:-1], dtype=torch.bool)
    return to_u8(history), to_u8(future), points, visible


@pytest.mark.parametrize("views_flow", ["own", "swapped"])
def test_a_residual_model_at_initialisation_predicts_a_flow_shifted_future(views_flow):
    """The future is the last history frame moved by the flow (each view its own): before any training
    (AdaLN-Zero output 0, x0-prediction) the ``residual`` warp model's sample is that future, far closer than
    the ``none`` model's or the copy of the last frame; each view is warped by its own view's flow only."""
    from tensordict import TensorDict

    size = 16
    history, future, points, visible = shifted_clip(size=size)
    if views_flow == "swapped":
        points = points.flip(1)
    ae = LatentAutoencoder(AutoencoderConfig(kind="pixel"), size)
    errors = {}
    for flow_warp in ("none", "residual"):
        torch.manual_seed(0)
        cfg = DynamicsConfig(
            hidden=32, depth=2, heads=2, patch_size=4, prediction_type="sample", flow_warp=flow_warp
        )
        m = FlowConditionedVideoDiT(cfg, ae, image_size=size, views=V, history=H, horizon=L, embedding_dim=E)
        td = TensorDict(
            {
                HISTORY_PIXELS: history,
                FLOW_POINTS: points,
                ("flow", "visible"): visible,
                "language_embedding": torch.randn(2, E),
            },
            batch_size=[2],
        )
        pred = m.generate_latents(td, 3, generator=[torch.Generator().manual_seed(i) for i in range(2)])
        errors[flow_warp] = float(((pred - ae.encode_frames(future)) ** 2).mean())
    last = ae.encode_frames(history[:, -1:]).expand(-1, L, -1, -1, -1, -1)
    copy = float(((last - ae.encode_frames(future)) ** 2).mean())
    if views_flow == "own":
        assert errors["residual"] < 1e-6 and errors["none"] > 0.1 and copy > 0.05, (errors, copy)
    else:  # the other view's motion: no better than copying
        assert errors["residual"] > 0.5 * copy, (errors, copy)


def force_clean_residual(module: FlowConditionedVideoDiT, future: torch.Tensor) -> None:
    """Make the denoiser predict (in its prediction type) the future latents ``future`` N×L×C×h×w (views
    folded) as the residual over the warp it reads: the base of its branch (conditional or not)."""
    a_bar = make_sampling_scheduler(module.generator.cfg, "ddpm").alphas_cumprod
    kind = module.generator.cfg.prediction_type

    def forward(noisy, history, timesteps, *args, warped=None, **kwargs):
        a = a_bar[timesteps].view(-1, 1, 1, 1, 1)
        x0 = future.repeat(noisy.shape[0] // future.shape[0], 1, 1, 1, 1) - warped
        eps = (noisy - a.sqrt() * x0) / (1 - a).sqrt()
        out = {"epsilon": eps, "sample": x0, "v_prediction": a.sqrt() * eps - (1 - a).sqrt() * x0}[kind]
        if module.denoiser.learn_sigma:
            out = torch.cat([out, torch.full_like(out, -1.0)], dim=2)
        return out

    module.denoiser.forward = forward


@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
@pytest.mark.parametrize("sampler", SAMPLERS)
def test_every_sampler_and_guidance_return_the_future_of_a_residual_warp_model(sampler, prediction_type):
    """Each guidance branch predicts the same future over its own base (the warped latents, or without the
    flow the unwarped last latent): every sampler returns that future at any guidance scale, so the
    unconditional branch is moved to and from the conditional base exactly."""
    m = make(flow_warp="residual", learn_sigma=sampler == "ddpm", prediction_type=prediction_type)
    td = sample()
    target = latents(m)
    force_clean_residual(m, fold_views(target))
    for scale in (1.0, 3.0):
        gens = [torch.Generator().manual_seed(i) for i in range(3)]
        out = m.generate(td.clone(), 4, generator=gens, guidance_scale=scale, sampler=sampler)
        assert torch.allclose(out[PRED_FUTURE_LATENTS], target, atol=1e-4), (scale, sampler)


@pytest.mark.parametrize("flow_warp", ["condition", "residual"])
def test_flow_warp_survives_save_and_load(flow_warp, tmp_path):
    m = make(flow_warp=flow_warp)
    randomise(m)
    m.save_pretrained(tmp_path / "dyn")
    loaded = FlowConditionedVideoDiT.from_pretrained(tmp_path / "dyn")
    assert loaded.generator.cfg.flow_warp == flow_warp
    assert loaded.pretrained_config()["dynamics"]["flow_warp"] == flow_warp
    gens = lambda: [torch.Generator().manual_seed(i) for i in range(3)]  # noqa: E731
    a = m.eval().generate_latents(sample(), 2, generator=gens())
    assert torch.allclose(loaded.generate_latents(sample(), 2, generator=gens()), a, atol=1e-6)


def test_a_record_written_before_flow_warp_loads_as_none(tmp_path):
    import json

    m = make()
    randomise(m)
    m.save_pretrained(tmp_path / "old")
    file = tmp_path / "old" / "config.json"
    doc = json.loads(file.read_text())
    del doc["config"]["dynamics"]["flow_warp"]
    file.write_text(json.dumps(doc))
    loaded = FlowConditionedVideoDiT.from_pretrained(tmp_path / "old")
    assert loaded.generator.cfg.flow_warp == "none" and loaded.denoiser.patch.proj.in_channels == 4
    record = {**m.pretrained_config(), "dynamics": doc["config"]["dynamics"]}
    assert FlowConditionedVideoDiT.build_pretrained(record, tmp_path).generator.cfg.flow_warp == "none"
