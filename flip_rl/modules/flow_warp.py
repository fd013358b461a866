"""Warping a frame by sparse point tracks: a dense displacement field from the tracks, then backward sampling.

Tracks follow :mod:`flip_rl.data.schema`: N×L×K×2 float, pixel units of an ``image_size`` frame, (u right,
v down), pixel centres at ``column + 0.5``; step 0 holds the query points (where each track starts) and
step l their positions l frames on. The points need not form a grid.

Field (:func:`dense_displacement`): at each cell of an h×w grid over the frame, the Gaussian-kernel-weighted
mean of the displacements ``points[:, l] - points[:, 0]`` of the points visible at step 0 and at step l,
the kernel centred on each point's START position with a bandwidth of ``bandwidth`` × the spacing K
evenly spread points would have (``image_size / sqrt(K)``). The weights are normalised by
``max(sum of weights, exp(-2))``: fully normalised wherever the kernel mass is at least that of one point
at two bandwidths, fading to zero motion farther from every visible point.

Warp (:func:`backward_warp`): ``out(x) = frame(x - d(x))`` by bilinear ``grid_sample`` (border padding).
The field holds FORWARD displacements indexed by source position, used here as if indexed by target
position: exact for locally uniform motion, off by about ``|d| · |grad d|`` where the motion varies (e.g.
at the edge of a moving object, which the warp smears over about a bandwidth).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from flip_rl.errors import InputError

MIN_KERNEL_MASS = math.exp(-2.0)  # the weight of one point at two bandwidths


def dense_displacement(
    points: torch.Tensor,
    visible: torch.Tensor,
    image_size: int,
    size: tuple[int, int],
    bandwidth: float = 0.5,
) -> torch.Tensor:
    """Tracks N×L×K×2 (pixels of an ``image_size`` frame) + visibility N×L×K → displacements N×L×2×h×w.

    ``size`` = (h, w) of the field, a grid over the whole frame; the displacements (x right, y down) are in
    cells of that grid (pixels scaled by w / image_size and h / image_size). ``bandwidth``: the kernel's
    standard deviation in units of ``image_size / sqrt(K)``. Computed in float32, outside any autocast.
    """
    if points.dim() != 4 or points.shape[-1] != 2 or visible.shape != points.shape[:-1]:
        raise InputError(
            f"dense_displacement: expected points N×L×K×2 and visible N×L×K, got {tuple(points.shape)} "
            f"and {tuple(visible.shape)}"
        )
    if bandwidth <= 0:
        raise InputError(f"dense_displacement: bandwidth={bandwidth}; expected > 0")
    with torch.autocast(points.device.type, enabled=False):
        return _dense_displacement(points.float(), visible, image_size, size, bandwidth)


def _dense_displacement(
    points: torch.Tensor, visible: torch.Tensor, image_size: int, size: tuple[int, int], bandwidth: float
) -> torch.Tensor:
    n, length, k, _ = points.shape
    h, w = size
    start = points[:, 0]  # N×K×2
    sigma = bandwidth * image_size / math.sqrt(k)
    # cell centres of the h×w grid in frame pixels
    ys = (torch.arange(h, device=points.device, dtype=points.dtype) + 0.5) * (image_size / h)
    xs = (torch.arange(w, device=points.device, dtype=points.dtype) + 0.5) * (image_size / w)
    dy2 = (ys[None, :, None] - start[:, None, :, 1]) ** 2  # N×h×K
    dx2 = (xs[None, :, None] - start[:, None, :, 0]) ** 2  # N×w×K
    kernel = torch.exp(-(dy2[:, :, None] + dx2[:, None]) / (2 * sigma**2)).reshape(n, h * w, k)
    valid = (visible & visible[:, :1]).to(points.dtype)  # N×L×K
    disp = (points - start[:, None]) * valid[..., None]  # N×L×K×2
    values = torch.cat([disp, valid[..., None]], dim=-1)  # N×L×K×3
    sums = kernel @ values.permute(0, 2, 1, 3).reshape(n, k, length * 3)  # N×(h·w)×(L·3)
    sums = sums.reshape(n, h, w, length, 3).permute(0, 3, 4, 1, 2)  # N×L×3×h×w
    field = sums[:, :, :2] / sums[:, :, 2:].clamp_min(MIN_KERNEL_MASS)
    scale = torch.tensor([w / image_size, h / image_size], device=points.device, dtype=points.dtype)
    return field * scale[:, None, None]


def backward_warp(frame: torch.Tensor, displacement: torch.Tensor) -> torch.Tensor:
    """``frame`` N×C×h×w sampled at ``x - displacement(x)`` → N×C×h×w (bilinear, border padding).

    ``displacement`` N×2×h×w in cells of the frame (x right, y down): content moves by it.
    """
    if frame.dim() != 4 or displacement.shape != (frame.shape[0], 2, *frame.shape[-2:]):
        raise InputError(
            f"backward_warp: expected frame N×C×h×w and displacement N×2×h×w, got {tuple(frame.shape)} "
            f"and {tuple(displacement.shape)}"
        )
    h, w = frame.shape[-2:]
    ys = torch.arange(h, device=frame.device, dtype=displacement.dtype) + 0.5
    xs = torch.arange(w, device=frame.device, dtype=displacement.dtype) + 0.5
    src_x = xs[None, None, :] - displacement[:, 0]  # N×h×w, in cells (pixel centres at index + 0.5)
    src_y = ys[None, :, None] - displacement[:, 1]
    grid = torch.stack([src_x * (2.0 / w) - 1.0, src_y * (2.0 / h) - 1.0], dim=-1)  # align_corners=False
    return F.grid_sample(
        frame, grid.to(frame.dtype), mode="bilinear", padding_mode="border", align_corners=False
    )


def warp_by_tracks(
    frame: torch.Tensor,
    points: torch.Tensor,
    visible: torch.Tensor,
    image_size: int,
    bandwidth: float = 0.5,
) -> torch.Tensor:
    """``frame`` N×C×h×w (any resolution covering the ``image_size`` frame) warped to each of the L steps of
    tracks N×L×K×2 (pixels) / visibility N×L×K → N×L×C×h×w (step 0: the frame itself up to interpolation)."""
    n, c, h, w = frame.shape
    length = points.shape[1]
    field = dense_displacement(points, visible, image_size, (h, w), bandwidth)  # N×L×2×h×w
    frames = frame[:, None].expand(n, length, c, h, w).reshape(n * length, c, h, w)
    return backward_warp(frames, field.reshape(n * length, 2, h, w)).view(n, length, c, h, w)
