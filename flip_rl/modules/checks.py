"""Input checks shared by every learned module: each raises :class:`InputError` naming the input and the expectation."""

from __future__ import annotations

from typing import Any

import torch

from flip_rl.errors import InputError


def check_pixels(
    pixels: torch.Tensor,
    name: Any,
    views: int | None = None,
    size: int | None = None,
    allow_float: bool = False,
) -> None:
    """Images ``...×V×3×H×W``: uint8 (or finite float when ``allow_float``), V = ``views``, H = W = ``size``."""
    want = f"...×{views if views is not None else 'V'}×3×{size or 'H'}×{size or 'W'} uint8"
    if not isinstance(pixels, torch.Tensor) or pixels.dim() < 4:
        got = tuple(pixels.shape) if isinstance(pixels, torch.Tensor) else type(pixels).__name__
        raise InputError(f"{name}: expected images {want}, got {got}")
    if pixels.dtype != torch.uint8 and not (allow_float and pixels.is_floating_point()):
        raise InputError(
            f"{name}: expected dtype uint8{' (or float)' if allow_float else ''}, got {pixels.dtype}"
        )
    v, c, h, w = pixels.shape[-4:]
    if c != 3 or (views is not None and v != views) or (size is not None and (h, w) != (size, size)):
        raise InputError(f"{name}: expected images {want}, got shape {tuple(pixels.shape)}")
    if pixels.is_floating_point():
        check_finite(pixels, name)


def check_finite(x: torch.Tensor, name: Any) -> None:
    """No NaN / inf anywhere in ``x`` (flows, embeddings)."""
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise InputError(f"{name}: expected finite values, got {bad} NaN/inf of {x.numel()}")


def check_last_dim(x: torch.Tensor, name: Any, dim: int) -> None:
    """The last dimension of ``x`` is ``dim`` (language embeddings E, points 2)."""
    if x.dim() < 1 or x.shape[-1] != dim:
        raise InputError(f"{name}: expected last dimension {dim}, got shape {tuple(x.shape)}")
    check_finite(x, name)
