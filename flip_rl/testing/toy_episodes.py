"""Toy episode stores: the ClipStore's episode interface in memory, filled with clearly distinct toy tasks.

Used by the value module's tests (value samples, the value loss and trainer, the value-curve figures). Task k
moves a bright square across a background of its own colour in its own direction, so progress and task
identity are both visible in every frame. Failed episodes stop halfway.

    store = make_toy_store(tasks=2, episodes_per_task=4, val_per_task=1, failures_per_task=1)
    store.episode_ids("train"); store.episode(eid)  # TensorDict[T]: ("obs","pixels") T×V×3×H×W uint8, ...
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict

from flip_rl.data.schema import EPISODE, LANGUAGE, PIXELS, STEP, SUCCESS, TASK_INDEX

_BACKGROUNDS = [(20, 30, 90), (90, 25, 20), (20, 80, 30), (70, 70, 20)]
_DIRECTIONS = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]


class InMemoryEpisodeStore:
    """Episodes kept in memory behind ``episode_ids``, ``episode``, ``tasks``, ``language_table``, ``meta``."""

    def __init__(
        self, language_table: torch.Tensor, tasks: list[dict[str, Any]], image_size: int, views: int
    ):
        self.language_table = language_table
        self.tasks = tasks
        self.meta = {
            "image_size": image_size,
            "views": [f"view{v}" for v in range(views)],
            "embedding_dim": int(language_table.shape[-1]),
        }
        self._episodes: list[TensorDict] = []
        self._splits: list[str] = []

    def add_episode(self, rows: TensorDict, split: str = "train") -> int:
        eid = len(self._episodes)
        rows = rows.clone()
        rows.set(EPISODE, torch.full((rows.batch_size[0],), eid, dtype=torch.int64))
        self._episodes.append(rows)
        self._splits.append(split)
        return eid

    def episode_ids(self, split: str) -> list[int]:
        return [e for e, s in enumerate(self._splits) if s == split]

    def episode(self, eid: int) -> TensorDict:
        return self._episodes[eid]


def toy_episode(
    task: int,
    length: int,
    image_size: int,
    views: int = 1,
    progress_end: float = 1.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Frames ``T×V×3×H×W`` uint8 of toy task ``task``: its square travels ``progress_end`` of its path."""
    g = generator if generator is not None else torch.Generator().manual_seed(task)
    s = image_size
    side = max(3, s // 5)
    dx, dy = _DIRECTIONS[task % len(_DIRECTIONS)]
    travel = s - side - 4
    jitter = (torch.rand(2, generator=g) - 0.5) * (s / 6)
    # start on the entry side of the path, centred across it
    u0 = 2 + (travel if dx < 0 else 0) + (0 if dx else travel / 2 + float(jitter[0]))
    v0 = 2 + (travel if dy < 0 else 0) + (0 if dy else travel / 2 + float(jitter[1]))
    frac = torch.linspace(0, 1, length) * progress_end
    us = u0 + dx * travel * frac
    vs = v0 + dy * travel * frac
    grid = torch.arange(s, dtype=torch.float32) + 0.5
    inside = (
        (grid[None, :, None] >= vs[:, None, None])
        & (grid[None, :, None] < vs[:, None, None] + side)
        & (grid[None, None, :] >= us[:, None, None])
        & (grid[None, None, :] < us[:, None, None] + side)
    )  # T×H×W
    bg = torch.tensor(_BACKGROUNDS[task % len(_BACKGROUNDS)], dtype=torch.uint8)
    frames = bg[None, :, None, None].expand(length, 3, s, s).clone()
    frames = torch.where(inside[:, None], torch.tensor(230, dtype=torch.uint8), frames)
    noise = torch.randint(-6, 7, frames.shape, generator=g)
    frames = (frames.int() + noise).clamp(0, 255).to(torch.uint8)
    return frames[:, None].expand(length, views, 3, s, s).clone()


def make_toy_store(
    tasks: int = 2,
    episodes_per_task: int = 4,
    val_per_task: int = 1,
    failures_per_task: int = 0,
    length: int = 16,
    image_size: int = 32,
    views: int = 1,
    embedding_dim: int = 16,
    seed: int = 0,
) -> InMemoryEpisodeStore:
    """An :class:`InMemoryEpisodeStore` of toy tasks: per task ``episodes_per_task`` train, ``val_per_task``
    val successes and ``failures_per_task`` failed (halfway) val episodes; lengths vary ±25% around ``length``."""
    g = torch.Generator().manual_seed(seed)
    table = torch.randn(tasks, embedding_dim, generator=g)
    table = table / table.norm(dim=-1, keepdim=True)
    names = [f"toy task {k}: move the square {['right', 'down', 'left', 'up'][k % 4]}" for k in range(tasks)]
    store = InMemoryEpisodeStore(
        table, [{"task_index": k, "language_instruction": n} for k, n in enumerate(names)], image_size, views
    )
    for k in range(tasks):
        plan = (
            [("train", 1.0)] * episodes_per_task
            + [("val", 1.0)] * val_per_task
            + [("val", 0.5)] * failures_per_task
        )
        for split, progress in plan:
            n = int(length * (0.75 + 0.5 * float(torch.rand(1, generator=g))))
            frames = toy_episode(k, n, image_size, views, progress, g)
            success = torch.zeros(n, dtype=torch.bool)
            success[-1] = progress >= 1.0
            rows = TensorDict(
                {
                    PIXELS: frames,
                    TASK_INDEX: torch.full((n,), k, dtype=torch.int64),
                    STEP: torch.arange(n),
                    SUCCESS: success,
                },
                batch_size=[n],
            )
            rows.set_non_tensor(LANGUAGE, names[k])
            store.add_episode(rows, split)
    return store
