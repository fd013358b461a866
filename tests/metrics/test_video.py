import math

import pytest
import torch

from flip_rl.errors import InputError
from flip_rl.metrics.video import latent_l2, psnr, ssim, video_metrics


def clips(b=2, t=3, v=2, s=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, t, v, 3, s, s, generator=g)


def test_psnr_known_values_and_per_clip_shape():
    x = clips()
    assert psnr(x, x).shape == (2,) and torch.allclose(psnr(x, x), torch.full((2,), 100.0))
    off = x.clone()
    off[0] = (off[0] + 0.1).clamp(max=2)  # no clamp at 1: MSE exactly 0.01 for clip 0
    p = psnr(off, x)
    assert math.isclose(float(p[0]), 20.0, rel_tol=1e-4) and float(p[1]) == 100.0


def test_uint8_and_float_inputs_agree():
    x = (clips() * 255).round().to(torch.uint8)
    y = (clips(seed=1) * 255).round().to(torch.uint8)
    assert torch.allclose(psnr(x, y), psnr(x.float() / 255, y.float() / 255))
    assert torch.allclose(ssim(x, y), ssim(x.float() / 255, y.float() / 255))


def test_ssim_is_one_for_identical_and_low_for_unrelated_noise():
    x = clips()
    assert torch.allclose(ssim(x, x), torch.ones(2), atol=1e-5)
    assert (ssim(x, clips(seed=3)) < 0.2).all()
    # a small brightness shift keeps structure: SSIM stays high, above noise
    assert (ssim((x * 0.9 + 0.05), x) > 0.9).all()


def test_latent_l2_and_video_metrics_average():
    a, b = torch.zeros(2, 4, 3), torch.ones(2, 4, 3)
    b[1] = 2
    assert torch.equal(latent_l2(a, b), torch.tensor([1.0, 4.0]))
    m = video_metrics(clips(), clips(seed=1), a, b)
    assert set(m) == {"psnr", "ssim", "latent_l2", "psnr_mean", "ssim_mean", "latent_l2_mean"}
    assert m["latent_l2_mean"] == 2.5 and isinstance(m["psnr_mean"], float)


def test_bad_shapes_raise():
    with pytest.raises(InputError, match="shape"):
        psnr(clips(), clips()[:1])
    with pytest.raises(InputError, match="window"):
        ssim(clips(s=8), clips(s=8))
