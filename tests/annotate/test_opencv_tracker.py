"""The OpenCV (DIS) video tracker: a known image translation is recovered; occlusion and edges hide points."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from flip_rl.annotate.grid import query_grid
from flip_rl.annotate.opencv_tracker import OpenCVTracker, sample_field
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE
from flip_rl.errors import InputError

SIZE, T, L = 64, 10, 6


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur((rng.random((256, 256, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    return cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)


def _translating(d: np.ndarray, views: int = 1) -> torch.Tensor:
    """T frames of a texture whose content moves by d (pixels) per frame → T×V×3×H×W uint8."""
    big = _texture()
    frames = []
    for t in range(T):
        m = np.float32([[1, 0, -(96 - d[0] * t)], [0, 1, -(96 - d[1] * t)]])
        frames.append(cv2.warpAffine(big, m, (SIZE, SIZE), flags=cv2.INTER_LINEAR).transpose(2, 0, 1))
    x = torch.from_numpy(np.stack(frames))[:, None]
    return x.expand(T, views, 3, SIZE, SIZE).contiguous()


def test_recovers_a_known_translation() -> None:
    d = np.array([1.3, -0.8])
    out = OpenCVTracker().track(_translating(d, views=2), grid=8, horizon=L)
    pts, vis = out[FLOW_POINTS].numpy(), out[FLOW_VISIBLE].numpy()
    assert pts.shape == (T, 2, L, 64, 2) and vis.shape == (T, 2, L, 64)
    grid = query_grid(8, SIZE).numpy()
    assert np.allclose(pts[:, :, 0], grid)
    steps = np.minimum(np.arange(T)[:, None] + np.arange(L)[None], T - 1) - np.arange(T)[:, None]  # T×L
    expected = grid[None, None] + steps[..., None, None] * d  # T×L×K×2
    inside = ((expected >= 3) & (expected < SIZE - 3)).all(-1)
    err = np.linalg.norm(pts[:, 0] - expected, axis=-1)
    assert err[inside].mean() < 0.15 and err[inside].max() < 0.6, (err[inside].mean(), err[inside].max())
    assert vis[:, 0][inside].mean() > 0.95
    # tracks past the last frame hold still
    assert np.allclose(pts[-1, :, 1:], pts[-1, :, :1])


def test_points_leaving_the_image_or_failing_the_check_become_invisible() -> None:
    d = np.array([4.0, 0.0])
    out = OpenCVTracker().track(_translating(d), grid=8, horizon=L)
    pts, vis = out[FLOW_POINTS].numpy()[:, 0], out[FLOW_VISIBLE].numpy()[:, 0]
    assert not vis[pts[..., 0] >= SIZE].any()
    # an opaque textured square sliding over a static background occludes the points it covers
    bg, fg = _texture(0)[:SIZE, :SIZE], _texture(1)[:24, :24]
    xs = [3 * t for t in range(T)]
    frames = []
    for x in xs:
        img = bg.copy()
        img[20:44, x : x + 24] = fg[:, : min(24, SIZE - x)]
        frames.append(img.transpose(2, 0, 1))
    vis = OpenCVTracker().track(torch.from_numpy(np.stack(frames))[:, None], grid=8, horizon=L)
    vis = vis[FLOW_VISIBLE].numpy()[:, 0]
    g = query_grid(8, SIZE).numpy()

    def under(x0: int, x1: int, margin: int = 0) -> np.ndarray:
        rows = (g[:, 1] >= 20 - margin) & (g[:, 1] < 44 + margin)
        return rows & (g[:, 0] >= x0 - margin) & (g[:, 0] < x1 + margin)

    covered, free = [], []
    for t in range(T - L):
        background = ~under(xs[t], xs[t] + 24)
        never = background & ~under(xs[t], xs[t + L - 1] + 24, margin=3)
        for i in range(1, L):
            covered.append(vis[t, i][background & under(xs[t + i], xs[t + i] + 24)])
            free.append(vis[t, i][never])
    assert np.concatenate(covered).mean() < 0.6 and np.concatenate(free).mean() > 0.95
    assert (vis[:, 1:] <= vis[:, :-1]).all(), "a lost point came back"


def test_sample_field_is_bilinear_at_pixel_centres() -> None:
    field = np.zeros((1, 4, 4, 2), np.float32)
    field[0, :, :, 0] = np.arange(4)[None, :]  # value = column index
    got = sample_field(field, np.array([0, 0]), np.array([[1.5, 2.5], [2.0, 0.5]]))
    assert np.allclose(got[:, 0], [1.0, 1.5])


def test_bad_frames_are_rejected() -> None:
    with pytest.raises(InputError, match="T×V×3×H×W"):
        OpenCVTracker().track(torch.zeros(4, 3, 8, 8, dtype=torch.uint8), grid=2, horizon=2)
    with pytest.raises(InputError, match="preset"):
        OpenCVTracker(preset="slowest")
