import pytest
import torch

from flip_rl.config import PolicyConfig
from flip_rl.data.schema import FLOW_POINTS, FUTURE_PIXELS, HISTORY_PIXELS
from flip_rl.errors import InputError
from flip_rl.modules.policy import (
    VARIANTS,
    ActionNormalizer,
    ImageEncoder,
    PlanConditionedDiffusionPolicy,
    PolicyDims,
    build_policy,
    random_shift,
    snap_last_dim,
)
from flip_rl.objectives.policy import PolicyDiffusionLoss
from flip_rl.testing.samples import make_synthetic_sample

torch.set_num_threads(1)


def _sample(b=3, **kw):
    kw = {"history": 2, "horizon": 4, "future": 5, "views": 2, "image_size": 32, "grid": 4, **kw}
    return make_synthetic_sample(b, action_horizon=16, **kw)


def _policy(variant="fv", td=None, **kw):
    td = _sample() if td is None else td
    if kw.get("denoiser") == "unet":
        kw = {"unet_channels": [16, 32], "unet_cond": 32, **kw}
    cfg = PolicyConfig(variant=variant, hidden=32, depth=2, heads=2, inference_steps=3, **kw)
    return PlanConditionedDiffusionPolicy(cfg, PolicyDims.from_sample(td)), td


def _randomize(module):
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)


@pytest.mark.parametrize("denoiser", ["transformer", "unet"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_action_chunk_shape_and_range(variant, denoiser):
    policy, td = _policy(variant, denoiser=denoiser)
    policy.normalizer.set_stats(-2 * torch.ones(7), 3 * torch.ones(7))
    out = policy(td.clone())
    action = out["action"]
    assert action.shape == (3, 16, 7)
    assert torch.isfinite(action).all()
    assert action.min() >= -2 and action.max() <= 3  # un-normalised into the training range


@pytest.mark.parametrize(
    ("variant", "flow", "video"),
    [("dp", False, False), ("f", True, False), ("v", False, True), ("fv", True, True)],
)
def test_in_keys_follow_the_variant_and_planner_keys(variant, flow, video):
    policy, _ = _policy(variant)
    assert (FLOW_POINTS in policy.in_keys) == flow
    assert (FUTURE_PIXELS in policy.in_keys) == video
    acting = policy.for_planner()
    assert (("plan", "flow") in acting.in_keys) == flow
    assert (("plan", "video") in acting.in_keys) == video
    assert acting.network is policy.network and acting.normalizer is policy.normalizer


def test_planner_view_reads_the_plan_keys_with_shared_weights():
    policy, td = _policy("fv")
    _randomize(policy)
    planner_td = td.exclude(FLOW_POINTS, FUTURE_PIXELS)
    planner_td["plan", "flow"] = td[FLOW_POINTS]
    planner_td["plan", "video"] = td[FUTURE_PIXELS][:, :4]  # the planner writes exactly L frames
    a = policy.sample(td, generator=torch.Generator().manual_seed(1))
    b = policy.for_planner().sample(planner_td, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)


@pytest.mark.parametrize("denoiser", ["transformer", "unet"])
@pytest.mark.parametrize(("variant", "key"), [("f", FLOW_POINTS), ("v", FUTURE_PIXELS), ("dp", FLOW_POINTS)])
def test_output_depends_on_the_plan_only_when_conditioned(variant, key, denoiser):
    policy, td = _policy(variant, denoiser=denoiser)
    _randomize(policy)
    other = td.clone()
    other[key] = other[key].flip(0)  # another sample's plan
    a = policy.sample(td, generator=torch.Generator().manual_seed(1))
    b = policy.sample(other, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(a, b) == (variant == "dp")


def test_gradients_reach_every_condition_encoder():
    policy, td = _policy("fv", denoiser="transformer", random_shift=2)
    loss = PolicyDiffusionLoss(policy)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    for _ in range(3):  # AdaLN-Zero / zero-gated cross-attention start as identity: take a few steps first
        opt.zero_grad()
        loss(td)["loss_diffusion"].backward()
        opt.step()
    net = policy.network
    for name, param in [
        ("image stem", net.image.stem.proj.weight),
        ("flow", net.flow[0].weight),
        ("language", net.language.weight),
        ("proprio", net.proprio.weight),
        ("context", net.context.blocks[0].attn.to_q.weight),
        ("cross-attention", net.blocks[0].cross.to_kv.weight),
    ]:
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_unet_gradients_reach_every_condition_encoder():
    policy, td = _policy("fv", denoiser="unet", random_shift=2)
    PolicyDiffusionLoss(policy)(td)["loss_diffusion"].backward()
    net = policy.network
    assert not hasattr(net, "blocks")  # no transformer denoiser built beside the U-Net
    for name, param in [
        ("image stem", net.image.stem.proj.weight),
        ("flow", net.flow[0].weight),
        ("language", net.language.weight),
        ("proprio", net.proprio.weight),
        ("context", net.context.blocks[0].attn.to_q.weight),
        ("condition", net.cond_proj.weight),
    ]:
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    assert all(p.grad is not None for p in net.unet.parameters())


def test_unknown_denoiser_is_rejected():
    with pytest.raises(InputError, match="policy.denoiser"):
        _policy("dp", denoiser="mlp")


def _moved_patch_images():
    """Two images: one bright 8×8 patch, then the same patch one patch further (away from the borders)."""
    a = torch.full((1, 3, 64, 64), -1.0)
    b = a.clone()
    a[..., 16:24, 16:24] = 1.0
    b[..., 24:32, 24:32] = 1.0
    return a, b


@pytest.mark.parametrize("pool", ["avg", "attention"])
def test_image_encoder_shapes_and_gradients(pool):
    enc = ImageEncoder(32, 8, 2, 64, pool=pool, heads=2)
    x = torch.rand(5, 3, 64, 64, requires_grad=True) * 2 - 1
    out = enc(x)
    assert out.shape == (5, 4, 32)
    out.square().mean().backward()
    assert enc.stem.proj.weight.grad.abs().sum() > 0
    if pool == "attention":
        assert enc.queries.grad.abs().sum() > 0


def test_average_pool_loses_where_in_a_cell_and_attention_pool_keeps_it():
    torch.manual_seed(0)
    a, b = _moved_patch_images()
    with torch.no_grad():
        avg = ImageEncoder(32, 8, 1, 64, pool="avg").eval()
        attn = ImageEncoder(32, 8, 1, 64, pool="attention", heads=2).eval()
        assert torch.allclose(avg(a), avg(b), atol=1e-5)  # translation-equivariant convs, then a sum
        assert (attn(a) - attn(b)).abs().max() > 1e-3


def test_attention_pool_learns_the_position_of_a_patch():
    """Regress the bright patch's column from one pooled token: the attention pool can, the average cannot."""
    torch.manual_seed(0)
    cols = torch.arange(1, 7)  # patch columns, away from the borders so the convs see the same context
    images = torch.full((len(cols), 3, 64, 64), -1.0)
    for i, c in enumerate(cols):
        images[i, :, 24:32, 8 * c : 8 * c + 8] = 1.0
    target = (cols.float() - 3.5) / 2.5
    errors = {}
    for pool in ["avg", "attention"]:
        enc = ImageEncoder(32, 8, 1, 64, pool=pool, heads=2)
        head = torch.nn.Linear(32, 1)
        opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=3e-3)
        for _ in range(150):
            opt.zero_grad()
            loss = (head(enc(images)[:, 0]).squeeze(-1) - target).square().mean()
            loss.backward()
            opt.step()
        errors[pool] = loss.item()
    assert errors["attention"] < 0.05 < errors["avg"]


def test_unknown_image_pool_is_rejected():
    with pytest.raises(InputError, match="image_pool"):
        ImageEncoder(32, 8, 2, 64, pool="max")


def test_normalizer_round_trip_and_range():
    g = torch.Generator().manual_seed(0)
    low = torch.randn(7, generator=g)
    high = low + torch.rand(7, generator=g) * 3 + 0.1
    high[5] = low[5]  # a constant dimension
    norm = ActionNormalizer(7)
    norm.set_stats(low, high)
    a = low + torch.rand(4, 16, 7, generator=g) * (high - low)
    x = norm.normalize(a)
    assert x.min() >= -1 and x.max() <= 1
    assert torch.all(x[..., 5] == 0)
    torch.testing.assert_close(norm.unnormalize(x), a)
    torch.testing.assert_close(norm.normalize(low), -torch.ones(7) * (high > low))
    torch.testing.assert_close(norm.normalize(high)[high > low], torch.ones(6))


def test_normalizer_rejects_bad_stats():
    norm = ActionNormalizer(7)
    with pytest.raises(InputError, match="low <= high"):
        norm.set_stats(torch.ones(7), torch.zeros(7))
    with pytest.raises(InputError, match="shape"):
        norm.set_stats(torch.zeros(6), torch.ones(6))


def test_normalizer_stats_are_in_the_state_dict():
    policy, _ = _policy("dp")
    policy.normalizer.set_stats(torch.zeros(7), torch.arange(1, 8).float())
    rebuilt = build_policy(policy.describe())
    rebuilt.load_state_dict(policy.state_dict())
    torch.testing.assert_close(rebuilt.normalizer.high, torch.arange(1, 8).float())


def test_bad_inputs_name_the_key():
    policy, td = _policy("f")
    bad = td.clone()
    bad[HISTORY_PIXELS] = bad[HISTORY_PIXELS][:, :, :1]
    with pytest.raises(InputError, match="history"):
        policy(bad)
    with pytest.raises(InputError, match="flow plan"):
        policy(td.exclude(FLOW_POINTS))
    with pytest.raises(InputError, match="variant"):
        _policy("xyz")
    with pytest.raises(InputError, match="DDIM steps"):
        policy.sample(td, steps=0)


def test_video_plan_shorter_than_horizon_is_rejected():
    policy, td = _policy("v")
    td[FUTURE_PIXELS] = td[FUTURE_PIXELS][:, :2]
    with pytest.raises(InputError, match="video plan"):
        policy(td)


def test_video_frames_keep_the_last():
    policy, _ = _policy("v", video_stride=3)
    assert policy.network.video_frames(8) == [2, 5, 7]
    assert policy.network.video_frames(4) == [2, 3]


def test_random_shift_is_a_crop_of_the_padded_image():
    img = torch.arange(2 * 1 * 1 * 6 * 6, dtype=torch.float32).view(2, 1, 1, 6, 6)
    assert torch.equal(random_shift(img, 0), img)
    out = random_shift(img, 2, generator=torch.Generator().manual_seed(0))
    assert out.shape == img.shape
    padded = torch.nn.functional.pad(img.view(2, 1, 6, 6), (2, 2, 2, 2), mode="replicate")
    for b in range(2):
        found = any(
            torch.equal(padded[b, :, i : i + 6, j : j + 6], out[b, 0]) for i in range(5) for j in range(5)
        )
        assert found


def test_gripper_snaps_to_the_levels_and_nothing_else_moves():
    policy, td = _policy("dp")
    _randomize(policy.network)
    policy.normalizer.set_stats(-torch.ones(7), torch.ones(7))
    snapped = policy.sample(td, generator=torch.Generator().manual_seed(1))
    policy.cfg.gripper_levels = []
    raw = policy.sample(td, generator=torch.Generator().manual_seed(1))
    assert set(snapped[..., -1].unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert not set(raw[..., -1].unique().tolist()) <= {-1.0, 0.0, 1.0}  # the denoiser's own output
    assert torch.equal(snapped[..., :-1], raw[..., :-1])
    expected = torch.where(raw[..., -1] > 0.5, 1.0, torch.where(raw[..., -1] < -0.5, -1.0, 0.0))
    assert torch.equal(snapped[..., -1], expected)


def test_snap_last_dim_picks_the_nearest_level():
    x = torch.tensor([[0.3, -0.9], [0.3, 0.26], [0.3, 0.24], [0.3, 5.0]])
    out = snap_last_dim(x, [-1.0, 0.5])
    assert out[:, 1].tolist() == [-1.0, 0.5, 0.5, 0.5] and torch.equal(out[:, 0], x[:, 0])
    assert snap_last_dim(x, []) is x


def test_proprio_indices_pick_what_the_policy_reads():
    td = _sample()  # proprio of 9 values
    policy, _ = _policy("dp", td=td, proprio_indices=[0, 2, 5])
    _randomize(policy)
    assert policy.network.proprio.in_features == 3
    other = td.clone()
    other["history", "proprio"][..., [1, 3, 4, 6, 7, 8]] += 5.0  # only values the policy does not read
    a = policy.sample(td, generator=torch.Generator().manual_seed(1))
    b = policy.sample(other, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    other["history", "proprio"][..., 2] += 5.0  # one it reads
    c = policy.sample(other, generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(a, c)
    for bad in ([0, 9], [1, 1]):
        with pytest.raises(InputError, match="policy.proprio_indices"):
            _policy("dp", td=td, proprio_indices=bad)


# -- PolicyDims: from a store's DataSpec (what training uses) and from a sample (the sample-based path) -----


def test_policy_dims_from_spec_equals_from_sample_on_a_store(tmp_path):
    from flip_rl.data.spec import DataSpec
    from flip_rl.testing.stores import write_synthetic_store

    store = write_synthetic_store(
        tmp_path / "s", tasks=1, episodes_per_task=2, views=2, grid=3, horizon=5, history=2, action_horizon=6
    )
    sample = store.sample(2, split="train", generator=torch.Generator().manual_seed(0))
    dims = PolicyDims.from_spec(DataSpec.from_store(store), store.action_horizon)
    assert dims == PolicyDims.from_sample(sample)
    assert (dims.history, dims.views, dims.plan_horizon, dims.num_points, dims.action_horizon) == (
        2,
        2,
        5,
        9,
        6,
    )


def test_policy_dims_from_a_spec_without_flows_or_with_a_bad_horizon_is_an_input_error():
    from flip_rl.data.spec import DataSpec

    meta = {"image_size": 32, "views": 1, "embedding_dim": 16, "proprio_dim": 9}
    with pytest.raises(InputError, match="no horizon"):
        PolicyDims.from_spec(DataSpec.from_meta(meta, 2, flows=False))
    spec = DataSpec.from_meta({**meta, "grid": 2, "horizon": 3}, 2)
    assert PolicyDims.from_spec(spec).action_horizon == PolicyConfig.action_horizon
    with pytest.raises(InputError, match="action_horizon=0"):
        PolicyDims.from_spec(spec, 0)
