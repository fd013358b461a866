import pytest
import torch

from flip_rl.errors import InputError
from flip_rl.modules.unet1d import ConditionalUnet1D

torch.set_num_threads(1)


def _unet(**kw):
    args = dict(action_dim=7, action_horizon=16, cond_dim=12, channels=[16, 32, 64])
    args.update(kw)
    return ConditionalUnet1D(**args)


def test_shape_and_gradients():
    net = _unet()
    x, cond = torch.randn(3, 16, 7, requires_grad=True), torch.randn(3, 12, requires_grad=True)
    out = net(x, cond)
    assert out.shape == (3, 16, 7)
    out.square().sum().backward()
    assert x.grad.abs().sum() > 0 and cond.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())


def test_output_depends_on_the_condition():
    torch.manual_seed(0)
    net = _unet()
    x = torch.randn(2, 16, 7)
    cond = torch.randn(1, 12).expand(2, 12).clone()
    cond[1] += 1.0
    out = net(x[:1].expand(2, 16, 7), cond)
    assert not torch.allclose(out[0], out[1], atol=1e-4)


def test_fits_a_conditioned_target():
    """A few hundred steps learn two chunks told apart only by the condition."""
    torch.manual_seed(0)
    net = _unet(cond_dim=2, channels=[16, 32])
    t = torch.linspace(-1, 1, 16)
    target = torch.stack([t[:, None].expand(16, 7), -t[:, None].expand(16, 7)])
    cond = torch.eye(2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    x = torch.zeros(2, 16, 7)
    for _ in range(200):
        loss = (net(x, cond) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.02


@pytest.mark.parametrize(
    "kw, match", [({"action_horizon": 10}, "multiple of 4"), ({"channels": [12, 30]}, "divisible by 8")]
)
def test_bad_sizes_are_named(kw, match):
    with pytest.raises(InputError, match=match):
        _unet(**kw)
