"""Flow pictures: direction colours, hidden invisible points, PNG and mp4 from a store via the CLI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flip_rl.cli import main
from flip_rl.errors import InputError
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.viz.flows import direction_colours, draw_flow, flow_comparison


def test_direction_colours_differ_by_direction_and_still_points_are_marked() -> None:
    pts = np.zeros((3, 3, 2), np.float32)
    pts[:, 0] = [[5, 5], [7, 5], [9, 5]]  # right
    pts[:, 1] = [[5, 5], [5, 3], [5, 1]]  # up
    pts[:, 2] = [[5, 5], [5, 5], [5, 5]]  # still
    colours, moves = direction_colours(pts, np.ones((3, 3), bool))
    assert moves.tolist() == [True, True, False]
    assert not np.array_equal(colours[0], colours[1])
    assert colours[0].argmax() == 0  # rightwards is red


def test_invisible_points_are_not_drawn() -> None:
    image = np.zeros((16, 16, 3), np.uint8)
    pts = np.zeros((2, 1, 2), np.float32)
    pts[:, 0] = [[4, 4], [12, 12]]
    shown = draw_flow(image, pts, np.ones((2, 1), bool), scale=2)
    hidden = draw_flow(image, pts, np.zeros((2, 1), bool), scale=2)
    assert shown.shape == (32, 32, 3) and shown.any() and not hidden.any()


def test_cli_writes_png_and_mp4(tmp_path, capsys) -> None:
    store = write_synthetic_store(tmp_path / "s", tasks=1, episodes_per_task=1, length=6, views=2)
    png, mp4 = tmp_path / "f.png", tmp_path / "f.mp4"
    assert main(["viz", "flows", str(store.path), "--episode", "0", "--out", str(png)]) == 0
    img = cv2.imread(str(png))
    assert img.shape == (32 * 4, 2 * 32 * 4 + 4, 3)
    assert main(["viz", "flows", "--store", str(store.path), "--episode", "0", "--out", str(mp4)]) == 0
    cap = cv2.VideoCapture(str(mp4))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == len(store.episode(0))
    assert main(["viz", "flows", str(store.path), "--episode", "0", "--out", str(tmp_path / "f.gif")]) == 2
    assert "mp4 or .png" in capsys.readouterr().err
    with pytest.raises(InputError):
        from flip_rl.viz.flows import render_episode_flows

        render_episode_flows(store.episode(0), tmp_path / "x.png", frame=99)


def test_flow_comparison_puts_true_and_predicted_side_by_side() -> None:
    import torch

    n, v, length, k, size = 2, 2, 4, 9, 16
    pixels = torch.full((n, v, 3, size, size), 100, dtype=torch.uint8)
    grid = (
        torch.stack(torch.meshgrid(torch.arange(3.0), torch.arange(3.0), indexing="xy"), -1).reshape(k, 2) * 5
        + 2
    )
    still = grid.expand(n, v, length, k, 2).clone()
    moving = still.clone()
    moving[..., 0] += torch.arange(length).float()[:, None] * 2  # every point moves right
    visible = torch.ones(n, v, length, k, dtype=torch.bool)
    image = flow_comparison(pixels, moving, visible, still, scale=4, gap=4)
    row_h, view_w = size * 4, size * 4
    assert image.shape == (n * row_h + (n - 1) * 4, 2 * (v * view_w + (v - 1) * 4) + 12, 3)
    true_half, pred_half = image[:row_h, : v * view_w + 4], image[:row_h, -(v * view_w + 4) :]
    # the moving (true) tracks are drawn in colour, the still (predicted) ones as grey dots only
    saturation = lambda im: im.max(-1).astype(int) - im.min(-1).astype(int)  # noqa: E731
    assert (saturation(true_half[20:]) > 60).sum() > 10 * (saturation(pred_half[20:]) > 60).sum()
