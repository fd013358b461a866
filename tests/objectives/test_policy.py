import pytest
import torch

from flip_rl.config import PolicyConfig
from flip_rl.data.schema import ACTION, ACTION_MASK
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
from flip_rl.objectives.policy import PolicyDiffusionLoss
from flip_rl.testing.samples import make_synthetic_sample

torch.set_num_threads(1)


def _setup(variant="fv", b=4, **kw):
    td = make_synthetic_sample(b, history=2, horizon=4, views=2, image_size=32, grid=4, action_horizon=16)
    td[ACTION] = torch.randn(b, 16, 7, generator=torch.Generator().manual_seed(1)).cumsum(1) * 0.1
    cfg = PolicyConfig(variant=variant, hidden=32, depth=2, heads=2, random_shift=0, **kw)
    policy = PlanConditionedDiffusionPolicy(cfg, PolicyDims.from_sample(td))
    flat = td[ACTION].flatten(0, 1)
    policy.normalizer.set_stats(flat.min(0).values, flat.max(0).values)
    return PolicyDiffusionLoss(policy), td


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon", "v_prediction"])
def test_loss_terms(prediction_type):
    loss, td = _setup(prediction_type=prediction_type)
    out = loss(td)
    assert out["loss_diffusion"].shape == ()
    assert torch.isfinite(out["loss_diffusion"]) and out["loss_diffusion"] > 0
    assert out["labelled_fraction"] == 1
    out["loss_diffusion"].backward()


def test_masked_steps_do_not_contribute():
    loss, td = _setup()
    mask = torch.ones(4, 16, dtype=torch.bool)
    mask[0] = False  # an action-free sample
    mask[1, 10:] = False  # a padded tail
    td[ACTION_MASK] = mask
    changed = td.clone()
    changed[ACTION][~mask] = float("nan")  # whatever is stored there
    a = loss(td, generator=torch.Generator().manual_seed(3))
    b = loss(changed, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a["loss_diffusion"], b["loss_diffusion"])
    assert torch.isfinite(b["loss_diffusion"])
    assert a["labelled_fraction"] == pytest.approx(mask.float().mean().item())
    # ...while changing a labelled step does change it
    moved = td.clone()
    moved[ACTION][2, 3] += 1.0
    c = loss(moved, generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(a["loss_diffusion"], c["loss_diffusion"])


def test_fully_masked_batch_gives_zero_loss():
    loss, td = _setup()
    td[ACTION_MASK] = torch.zeros(4, 16, dtype=torch.bool)
    out = loss(td)
    assert out["loss_diffusion"] == 0
    out["loss_diffusion"].backward()


def test_set_keys():
    loss, td = _setup()
    td["expert_action"] = td.pop(ACTION)
    loss.set_keys(action="expert_action")
    assert torch.isfinite(loss(td)["loss_diffusion"])


def test_wrong_action_shape_is_rejected():
    loss, td = _setup()
    td[ACTION] = td[ACTION][:, :8]
    with pytest.raises(ValueError, match="action"):
        loss(td)


@pytest.mark.parametrize("variant", ["fv", pytest.param("dp", marks=pytest.mark.slow)])
def test_overfits_a_few_action_chunks(variant):
    torch.manual_seed(0)
    loss, td = _setup(variant)
    policy = loss.policy
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    true = td[ACTION]
    baseline = ((true - true.mean((0, 1))) ** 2).mean().item()  # best constant prediction

    def mse():
        policy.eval()
        pred = policy.sample(td, steps=4, generator=torch.Generator().manual_seed(0))
        policy.train()
        return ((pred - true) ** 2).mean().item()

    before = mse()
    first = loss(td)["loss_diffusion"].item()
    for _ in range(250):
        opt.zero_grad()
        out = loss(td)["loss_diffusion"]
        out.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
    after = mse()
    assert out.item() < 0.2 * first
    assert after < 0.2 * baseline < before
