"""Synthetic model samples: a batch in the model-sample layout of :mod:`flip_rl.data.schema`, without a store
(moving squares, their exact flows, one language embedding per task)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from flip_rl.data.schema import (
    ACTION,
    ACTION_DIM,
    ACTION_MASK,
    FLOW_POINTS,
    FLOW_VISIBLE,
    FUTURE_PIXELS,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE_EMBEDDING,
    TASK_INDEX,
    grid_points,
)


def make_synthetic_sample(
    batch_size: int = 4,
    *,
    history: int = 2,
    horizon: int = 4,
    future: int | None = None,
    views: int = 1,
    image_size: int = 32,
    grid: int = 4,
    embedding_dim: int = 16,
    proprio_dim: int = 9,
    action_horizon: int = 4,
    num_tasks: int = 2,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """A batch of model samples (the layout of flip_rl.data.schema) of a bright square moving over a dark background.

    The square moves with a per-sample constant velocity (pixels/frame); the flow of grid points on the
    square follows it, background points stay still. Language embeddings are one random vector per task.
    Used by tests and benchmarks of every module, so they can learn something real without LIBERO.

        td = make_synthetic_sample(4, history=2, horizon=4, views=2, image_size=32, grid=4)
        td[HISTORY_PIXELS].shape  # 4×2×2×3×32×32 uint8; FLOW_POINTS 4×2×4×16×2; ACTION 4×4×7
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    future = horizon if future is None else future
    b, h, f, s = batch_size, history, future, image_size
    total = h + f
    side = max(4, s // 4)
    start = torch.rand(b, 2, generator=g) * (s - side - 8) + 4
    vel = (torch.rand(b, 2, generator=g) * 2 - 1) * (s / (4.0 * max(total, 1)))
    times = torch.arange(total, dtype=torch.float32) - (h - 1)  # 0 at the current frame t
    corners = start[:, None, :] + vel[:, None, :] * times[None, :, None]  # B×T×2 (u, v) of the top-left
    ys = torch.arange(s, dtype=torch.float32) + 0.5
    inside_u = (ys[None, None, :] >= corners[..., 0:1]) & (ys[None, None, :] < corners[..., 0:1] + side)
    inside_v = (ys[None, None, :] >= corners[..., 1:2]) & (ys[None, None, :] < corners[..., 1:2] + side)
    mask = inside_v[..., :, None] & inside_u[..., None, :]  # B×T×H×W
    colors = torch.randint(128, 256, (b, 3), generator=g).to(torch.uint8)
    frames = torch.full((b, total, 3, s, s), 20, dtype=torch.uint8)
    frames = torch.where(mask[:, :, None], colors[:, None, :, None, None], frames)
    frames = frames[:, :, None].expand(b, total, views, 3, s, s).clone()

    grid_uv = grid_points(grid, s, s)  # K×2
    c0 = corners[:, h - 1]  # B×2
    on_square = ((grid_uv[None] >= c0[:, None]) & (grid_uv[None] < c0[:, None] + side)).all(-1)  # B×K
    steps = torch.arange(horizon, dtype=torch.float32)
    motion = vel[:, None, None, :] * steps[None, :, None, None]  # B×L×1×2
    points = grid_uv[None, None] + motion * on_square[:, None, :, None]  # B×L×K×2
    points = points[:, None].expand(b, views, horizon, grid * grid, 2).clone()
    visible = ((points >= 0) & (points < s)).all(-1)

    task = torch.randint(num_tasks, (b,), generator=g)
    table = torch.randn(num_tasks, embedding_dim, generator=g)
    table = table / table.norm(dim=-1, keepdim=True)
    action = torch.zeros(b, action_horizon, ACTION_DIM)
    action[..., :2] = (vel / (vel.norm(dim=-1, keepdim=True) + 1e-6))[:, None]
    proprio = torch.randn(b, h, proprio_dim, generator=g)
    return TensorDict(
        {
            HISTORY_PIXELS: frames[:, :h],
            HISTORY_PROPRIO: proprio,
            FUTURE_PIXELS: frames[:, h:],
            FLOW_POINTS: points,
            FLOW_VISIBLE: visible,
            LANGUAGE_EMBEDDING: table[task],
            ACTION: action,
            ACTION_MASK: torch.ones(b, action_horizon, dtype=torch.bool),
            TASK_INDEX: task,
        },
        batch_size=[b],
    )


__all__ = ["make_synthetic_sample"]
