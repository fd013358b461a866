"""Video-generation metrics: PSNR and SSIM in pixel space, L2 in the autoencoder's latent space.

Clips are ``B×T×...×C×H×W`` (any dims between T and C, e.g. views); uint8 clips are read as [0, 255],
float clips as [0, 1]. Every metric returns one value per clip (B); :func:`video_metrics` also averages.

- PSNR: ``10·log10(1 / MSE)`` with the MSE over the whole clip (pixels in [0, 1]); capped at 100 dB.
- SSIM: Wang et al. 2004 with an 11×11 Gaussian window (σ = 1.5), K1 = 0.01, K2 = 0.03, on each
  channel of each frame ("valid" windows), averaged over the clip.
- latent L2: mean squared difference of the (unit-variance) latents, per clip.
No FVD: it needs I3D weights that are not available here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from flip_rl.errors import InputError


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x.float() / 255.0 if x.dtype == torch.uint8 else x.float()


def _check_pair(pred: torch.Tensor, target: torch.Tensor, what: str, min_dim: int = 2) -> None:
    if pred.shape != target.shape:
        raise InputError(
            f"{what}: prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}"
        )
    if pred.dim() < min_dim:
        raise InputError(f"{what}: expected clips B×T×...×C×H×W, got shape {tuple(pred.shape)}")


def psnr(pred: torch.Tensor, target: torch.Tensor, max_db: float = 100.0) -> torch.Tensor:
    """Per-clip PSNR in dB (B) of clips B×...; pixels uint8 [0, 255] or float [0, 1]."""
    _check_pair(pred, target, "psnr")
    mse = ((_unit(pred) - _unit(target)) ** 2).flatten(1).mean(1)
    return (10 * torch.log10(1.0 / mse.clamp_min(10 ** (-max_db / 10)))).clamp(max=max_db)


def _gaussian_window(size: int, sigma: float, device: torch.device) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]  # 1×1×size×size


def ssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    window: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
) -> torch.Tensor:
    """Per-clip mean SSIM (B) of clips B×...×C×H×W; pixels uint8 [0, 255] or float [0, 1]."""
    _check_pair(pred, target, "ssim", min_dim=4)
    b = pred.shape[0]
    h, w = pred.shape[-2:]
    if h < window or w < window:
        raise InputError(f"ssim: frames of {h}×{w} px are smaller than the {window}×{window} window")
    x = _unit(pred).reshape(-1, 1, h, w)
    y = _unit(target).reshape(-1, 1, h, w)
    g = _gaussian_window(window, sigma, x.device)
    mu_x, mu_y = F.conv2d(x, g), F.conv2d(y, g)
    sxx = F.conv2d(x * x, g) - mu_x**2
    syy = F.conv2d(y * y, g) - mu_y**2
    sxy = F.conv2d(x * y, g) - mu_x * mu_y
    c1, c2 = k1**2, k2**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.reshape(b, -1).mean(1)


def latent_l2(pred_latents: torch.Tensor, target_latents: torch.Tensor) -> torch.Tensor:
    """Per-clip mean squared latent difference (B) of latent clips B×...."""
    _check_pair(pred_latents, target_latents, "latent_l2")
    return ((pred_latents.float() - target_latents.float()) ** 2).flatten(1).mean(1)


def video_metrics(
    pred: torch.Tensor,
    target: torch.Tensor,
    pred_latents: torch.Tensor | None = None,
    target_latents: torch.Tensor | None = None,
) -> dict[str, torch.Tensor | float]:
    """``{"psnr", "ssim"[, "latent_l2"]}`` per clip (tensors B) and ``"<name>_mean"`` averages (floats)."""
    out: dict[str, torch.Tensor | float] = {"psnr": psnr(pred, target), "ssim": ssim(pred, target)}
    if pred_latents is not None and target_latents is not None:
        out["latent_l2"] = latent_l2(pred_latents, target_latents)
    for k in list(out):
        out[f"{k}_mean"] = float(out[k].mean())
    return out
