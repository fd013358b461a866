import pytest
import torch

from flip_rl.annotate.grid import query_grid
from flip_rl.errors import InputError
from flip_rl.modules.flow_warp import backward_warp, dense_displacement, warp_by_tracks

S = 16


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def square_image() -> torch.Tensor:
    """1×1×16×16: a bright 4×4 square at rows 6..9, columns 4..7."""
    img = torch.zeros(1, 1, S, S)
    img[..., 6:10, 4:8] = 1.0
    return img


def tracks(displacement: tuple[float, float], grid: int = 8, length: int = 3) -> torch.Tensor:
    """1×L×K×2 tracks of a grid moving by ``displacement`` pixels per step."""
    start = query_grid(grid, S)
    step = torch.arange(length, dtype=torch.float32)[:, None, None]
    return (start[None] + step * torch.tensor(displacement))[None]


def test_a_uniform_flow_moves_the_square_by_its_displacement():
    pts = tracks((3.0, 0.0), length=2)
    vis = torch.ones(pts.shape[:-1], dtype=torch.bool)
    field = dense_displacement(pts, vis, S, (S, S))
    assert field.shape == (1, 2, 2, S, S)
    assert torch.allclose(field[:, 1, 0], torch.full((1, S, S), 3.0), atol=1e-4)
    assert torch.allclose(field[:, 1, 1], torch.zeros(1, S, S), atol=1e-4)
    out = warp_by_tracks(square_image(), pts, vis, S)
    expected = torch.zeros(1, 1, S, S)
    expected[..., 6:10, 7:11] = 1.0
    assert torch.allclose(out[:, 1], expected, atol=1e-4)
    assert torch.allclose(out[:, 0], square_image(), atol=1e-5)


def test_displacements_scale_to_the_field_resolution():
    pts = tracks((4.0, -2.0), length=2)
    vis = torch.ones(pts.shape[:-1], dtype=torch.bool)
    half = dense_displacement(pts, vis, S, (S // 2, S // 2))  # a latent grid of 8×8 cells of 2 px
    assert torch.allclose(half[:, 1, 0], torch.full((1, 8, 8), 2.0), atol=1e-4)
    assert torch.allclose(half[:, 1, 1], torch.full((1, 8, 8), -1.0), atol=1e-4)


def test_zero_flow_is_the_identity():
    img = torch.rand(2, 3, S, S, generator=torch.Generator().manual_seed(0))
    pts = tracks((0.0, 0.0)).expand(2, -1, -1, -1)
    vis = torch.ones(pts.shape[:-1], dtype=torch.bool)
    out = warp_by_tracks(img, pts, vis, S)
    assert torch.allclose(out, img[:, None].expand_as(out), atol=1e-5)
    assert torch.allclose(backward_warp(img, torch.zeros(2, 2, S, S)), img, atol=1e-5)


def test_invisible_points_contribute_nothing():
    pts = tracks((3.0, 0.0), length=2)
    vis = torch.ones(pts.shape[:-1], dtype=torch.bool)
    hidden = vis.clone()
    hidden[:, 1, ::2] = False  # half the points lost at step 1
    moved = pts.clone()
    moved[:, 1, ::2] += torch.tensor([-50.0, 20.0])  # ... and their tracks gone wild
    a = dense_displacement(pts, hidden, S, (S, S))
    b = dense_displacement(moved, hidden, S, (S, S))
    assert torch.equal(a, b)
    # the visible half still move (every other column of points: all but the image's first column)
    assert torch.allclose(a[:, 1, 0, :, 1:], torch.full((1, S, S - 1), 3.0), atol=1e-3)
    nothing = torch.zeros_like(vis)
    assert torch.equal(dense_displacement(moved, nothing, S, (S, S)), torch.zeros(1, 2, 2, S, S))


def test_far_from_every_point_the_motion_falls_back_to_zero():
    pts = torch.tensor([[[[2.0, 2.0]], [[5.0, 2.0]]]])  # 1×2×1×2: one point in the corner, 3 px right
    vis = torch.ones(1, 2, 1, dtype=torch.bool)
    field = dense_displacement(pts, vis, S, (S, S), bandwidth=0.1)  # sigma = 1.6 px
    assert torch.allclose(field[0, 1, 0, 1, 1], torch.tensor(3.0), atol=1e-3)  # at the point
    assert field[0, 1, 0, -1, -1].abs() < 1e-6  # the far corner stays still


def test_points_off_any_grid_give_fields_of_every_step():
    g = torch.Generator().manual_seed(0)
    n, length, k = 3, 5, 7
    pts = torch.rand(n, length, k, 2, generator=g) * S
    vis = torch.rand(n, length, k, generator=g) > 0.3
    field = dense_displacement(pts, vis, S, (4, 6))
    assert field.shape == (n, length, 2, 4, 6) and torch.isfinite(field).all()
    frame = torch.rand(n, 4, 4, 6, generator=g)
    assert warp_by_tracks(frame, pts, vis, S).shape == (n, length, 4, 4, 6)


def test_gradients_flow_to_the_warped_tensor():
    img = square_image().requires_grad_(True)
    pts = tracks((1.5, 0.5))
    vis = torch.ones(pts.shape[:-1], dtype=torch.bool)
    out = warp_by_tracks(img, pts, vis, S)
    (out * torch.arange(out.numel()).view_as(out)).sum().backward()
    assert img.grad is not None and img.grad.abs().sum() > 0


def test_bad_shapes_raise():
    with pytest.raises(InputError, match="N×L×K×2"):
        dense_displacement(torch.zeros(2, 3, 2), torch.zeros(2, 3, dtype=torch.bool), S, (S, S))
    with pytest.raises(InputError, match="N×2×h×w"):
        backward_warp(torch.zeros(1, 1, S, S), torch.zeros(1, 2, S, S + 1))
