"""Synthetic clip stores: a real on-disk :class:`~flip_rl.data.store.ClipStore` of moving squares with exact
flows and hashed language, written in a second or two, for tests and benchmarks that need a store.

    store = write_synthetic_store(tmp_path / "store", tasks=2, episodes_per_task=3, length=12)
    batch = store.sample(4)                     # TensorDict[4] in the model-sample layout
    rows = synthetic_episode(20, image_size=32)  # one episode's schema rows, for ``store.add_episode``
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDict

from flip_rl.config import DataConfig, PolicyConfig
from flip_rl.data.schema import ACTION, ACTION_DIM, FLOW_POINTS, FLOW_VISIBLE, PIXELS, PROPRIO, grid_points
from flip_rl.data.store import ClipStore


def synthetic_episode(
    length: int,
    *,
    image_size: int = 32,
    views: int = 1,
    grid: int = 4,
    horizon: int = 4,
    proprio_dim: int = 9,
    with_actions: bool = True,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Schema rows of a bright square moving at constant velocity over a dark background, with exact tracks
    (grid points on the square move with it, others stay still, tracks hold still past the last frame)."""
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    s, t_len = image_size, length
    side = max(4, s // 4)
    room = s - side - 2
    start = 1 + torch.rand(2, generator=g) * room * 0.5
    vel = torch.rand(2, generator=g) * (room * 0.5 / max(t_len - 1, 1))
    vel = vel * torch.where(torch.rand(2, generator=g) < 0.5, -1.0, 1.0)
    start = torch.where(vel < 0, start + room * 0.5, start)
    corner = start[None] + vel[None] * torch.arange(t_len, dtype=torch.float32)[:, None]  # T×2 (u, v)
    c = torch.arange(s, dtype=torch.float32) + 0.5
    in_u = (c[None] >= corner[:, 0:1]) & (c[None] < corner[:, 0:1] + side)
    in_v = (c[None] >= corner[:, 1:2]) & (c[None] < corner[:, 1:2] + side)
    mask = in_v[:, :, None] & in_u[:, None, :]
    color = torch.randint(128, 256, (3,), generator=g).to(torch.uint8)
    frames = torch.where(mask[:, None], color[None, :, None, None], torch.tensor(20, dtype=torch.uint8))
    pixels = frames[:, None].expand(t_len, views, 3, s, s).clone()
    grid_uv = grid_points(grid, s, s)  # K×2
    on = ((grid_uv[None] >= corner[:, None]) & (grid_uv[None] < corner[:, None] + side)).all(-1)  # T×K
    fut = torch.minimum(torch.arange(t_len)[:, None] + torch.arange(horizon)[None], torch.tensor(t_len - 1))
    steps = (fut - torch.arange(t_len)[:, None]).float()  # T×L frames actually moved
    points = grid_uv[None, None] + vel[None, None, None] * steps[..., None, None] * on[:, None, :, None]
    points = points[:, None].expand(t_len, views, horizon, grid * grid, 2).clone()
    visible = ((points >= 0) & (points < s)).all(-1)
    proprio = torch.cat([corner / s, torch.zeros(t_len, max(proprio_dim - 2, 0))], -1)[:, :proprio_dim]
    rows = TensorDict(
        {PIXELS: pixels, FLOW_POINTS: points, FLOW_VISIBLE: visible, PROPRIO: proprio}, batch_size=[t_len]
    )
    if with_actions:
        action = torch.zeros(t_len, ACTION_DIM)
        action[:, :2] = vel / vel.norm().clamp_min(1e-6)
        rows.set(ACTION, action)
    return rows


def write_synthetic_store(
    path: str | os.PathLike,
    *,
    tasks: int = 2,
    episodes_per_task: int = 3,
    length: int = 12,
    image_size: int = 32,
    views: int = 1,
    grid: int = 4,
    horizon: int = 4,
    proprio_dim: int = 9,
    language_encoder: str = "hash:16",
    val_episodes_per_task: int = 1,
    with_actions: bool = True,
    seed: int = 0,
    history: int = DataConfig.history,
    future: int | None = None,
    action_horizon: int = PolicyConfig.action_horizon,
) -> ClipStore:
    """A small fake store (moving squares, exact flows, hashed language) for tests and benchmarks.

    Episode lengths vary (``length`` .. ``length + 3``); task i's instruction is ``"synthetic task i"``.
    """
    store = ClipStore.create(
        path,
        image_size=image_size,
        views=[f"view{i}" for i in range(views)],
        grid=grid,
        horizon=horizon,
        proprio_dim=proprio_dim,
        language_encoder=language_encoder,
        val_episodes_per_task=val_episodes_per_task,
        capacity=tasks * episodes_per_task * (length + 3),
        history=history,
        future=future,
        action_horizon=action_horizon,
        tracker="synthetic",
    )
    g = torch.Generator().manual_seed(seed)
    for e in range(episodes_per_task):
        for task in range(tasks):
            rows = synthetic_episode(
                length + int(torch.randint(4, (1,), generator=g)),
                image_size=image_size,
                views=views,
                grid=grid,
                horizon=horizon,
                proprio_dim=proprio_dim,
                with_actions=with_actions,
                generator=g,
            )
            store.add_episode(
                rows, language=f"synthetic task {task}", success=True, source=f"synthetic/{task}/{e}"
            )
    return store


__all__ = ["synthetic_episode", "write_synthetic_store"]
