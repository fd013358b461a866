"""The CoTracker adapter: conventions with a stand-in predictor; the real model only where weights exist."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from flip_rl.annotate.cotracker import CoTrackerAdapter, load_cotracker
from flip_rl.annotate.grid import query_grid
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE
from flip_rl.errors import InputError

VELOCITY = torch.tensor([0.75, -0.5])


class ConstantVelocityPredictor:
    """CoTracker's contract (pixel centres at integers): every query moves by VELOCITY per frame."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def __call__(self, video: torch.Tensor, queries: torch.Tensor):
        b, t = video.shape[:2]
        self.calls.append((tuple(video.shape), tuple(queries.shape)))
        assert video.dtype == torch.float32 and (queries[..., 0] == 0).all()
        steps = torch.arange(t, dtype=torch.float32)[None, :, None, None]
        tracks = queries[:, None, :, 1:] + steps * VELOCITY
        return tracks, torch.ones(b, t, queries.shape[1])


def test_adapter_converts_conventions_and_holds_still_at_the_end() -> None:
    model = ConstantVelocityPredictor()
    frames = torch.randint(0, 255, (5, 2, 3, 32, 32), dtype=torch.uint8)
    out = CoTrackerAdapter(model=model, window_batch=2).track(frames, grid=4, horizon=3)
    pts, vis = out[FLOW_POINTS], out[FLOW_VISIBLE]
    assert pts.shape == (5, 2, 3, 16, 2) and vis.all()
    grid = query_grid(4, 32)
    assert torch.allclose(pts[:, :, 0], grid.expand(5, 2, 16, 2))
    assert torch.allclose(pts[0, 0, 2], grid + 2 * VELOCITY)  # +0.5 convention round-trips
    assert torch.allclose(pts[3, 0, 2], pts[3, 0, 1]) and torch.allclose(pts[4, 0, 1], grid)
    assert len(model.calls) == 2 * 3 and model.calls[0] == ((2, 3, 3, 32, 32), (2, 16, 3))


def test_missing_weights_give_clear_errors(tmp_path) -> None:
    with pytest.raises(InputError, match="cotracker-path"):
        CoTrackerAdapter()
    with pytest.raises(InputError, match="does not exist"):
        load_cotracker(tmp_path / "nope.pth")
    with pytest.raises(InputError, match="hubconf"):
        load_cotracker(tmp_path)


COTRACKER_PATH = os.environ.get("FLIP_RL_COTRACKER_PATH")


@pytest.mark.skipif(not COTRACKER_PATH, reason="no local CoTracker weights (set FLIP_RL_COTRACKER_PATH)")
def test_real_cotracker_follows_a_translation() -> None:
    tracker = CoTrackerAdapter(COTRACKER_PATH)
    rng = np.random.default_rng(0)
    base = torch.from_numpy((rng.random((3, 160, 160)) * 255).astype(np.uint8))
    frames = torch.stack([base[:, 40 - t : 104 - t, 40:104] for t in range(8)])[:, None]  # content moves down
    pts = tracker.track(frames, grid=4, horizon=4)[FLOW_POINTS]
    assert torch.allclose(pts[0, 0, 3, :, 1] - pts[0, 0, 0, :, 1], torch.full((16,), 3.0), atol=1.0)
