"""The data shapes of a clip store, read once from its ``store.json`` meta.

    spec = DataSpec.from_store(store, history=cfg.data.history)   # a ClipStore (or its path)
    spec = DataSpec.from_meta(store.meta, history=2)               # the meta dict alone
    spec = DataSpec.from_policy_dims(policy.dims)                  # a trained policy's saved dims
    spec.image_size, spec.views, spec.horizon, spec.num_points, spec.embedding_dim

Trainers, planners and benchmarks build their modules' shapes from one :class:`DataSpec`.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flip_rl.data.schema import ACTION_DIM
from flip_rl.data.store import META_FILE, ClipStore
from flip_rl.errors import InputError

REQUIRED = ("image_size", "views", "grid", "horizon", "embedding_dim")
FLOW_FIELDS = ("grid", "horizon")  # optional with flows=False


@dataclass(frozen=True)
class DataSpec:
    """The shapes of a store's model samples (all counts; sizes in pixels).

    image_size: H = W of every frame, px. views: V camera views; view_names: their names (``()`` where the
    meta gives only a count). history: h frames of image history (a setting of the config: the store does not
    record it). horizon: L, flow steps per track. grid: G, query points per side; num_points: K = G² tracked
    points per view (horizon, grid, num_points: None for an episode store without flow tracks, read with
    ``flows=False``). embedding_dim: E, width of a language embedding. proprio_dim: P, width of a proprio
    vector (None while the store holds no episode). action_dim: A, width of an action.
    """

    image_size: int
    views: int
    history: int
    horizon: int | None
    grid: int | None
    num_points: int | None
    embedding_dim: int
    proprio_dim: int | None
    action_dim: int = ACTION_DIM
    view_names: tuple[str, ...] = ()

    @classmethod
    def from_meta(
        cls, meta: dict[str, Any], history: int, source: str = "clip store meta", *, flows: bool = True
    ) -> DataSpec:
        """From a store's ``meta`` (image_size, views, grid, horizon, embedding_dim; num_points, proprio_dim
        and action_dim where present) and the config's history h. ``flows=False``: the store may lack flow
        tracks (no grid / horizon). Raises InputError naming ``source`` and the missing or malformed field."""
        if not isinstance(meta, dict):
            raise InputError(f"{source}: expected a dict of store meta, got {type(meta).__name__}")
        required = REQUIRED if flows else tuple(k for k in REQUIRED if k not in FLOW_FIELDS)
        missing = [k for k in required if k not in meta]
        if missing:
            raise InputError(f"{source} lacks {missing[0]!r}; expected {', '.join(required)}")

        def count(key: str, value: Any, what: str = "an integer >= 1") -> int:
            if not _is_count(value):
                hint = " (set when the store's first task is added)" if key == "embedding_dim" else ""
                raise InputError(f"{source}: {key}={value!r}; expected {what}{hint}")
            return int(value)

        size = meta["image_size"]
        if isinstance(size, list | tuple):
            if len(size) != 2 or size[0] != size[1]:
                raise InputError(
                    f"{source}: image_size={size!r}; expected square frames (one int, or [H, H])"
                )
            size = size[0]
        views = meta["views"]
        names: tuple[str, ...] = ()
        if isinstance(views, list | tuple):
            if not views or not all(isinstance(v, str) for v in views):
                raise InputError(f"{source}: views={views!r}; expected a non-empty list of view names")
            names, views = tuple(views), len(views)
        grid: int | None = None
        horizon: int | None = None
        num_points: int | None = None
        if flows or "grid" in meta or "horizon" in meta:
            grid, horizon = count("grid", meta.get("grid")), count("horizon", meta.get("horizon"))
            num_points = count("num_points", meta.get("num_points", grid**2))
            if num_points != grid**2:
                raise InputError(f"{source}: num_points={num_points}; expected grid² = {grid**2}")
        proprio = meta.get("proprio_dim")
        return cls(
            image_size=count("image_size", size),
            views=count("views", views, "a view count >= 1 or a list of view names"),
            history=count("history", history, "an integer >= 1 (the config's data.history)"),
            horizon=horizon,
            grid=grid,
            num_points=num_points,
            embedding_dim=count("embedding_dim", meta["embedding_dim"]),
            proprio_dim=None if proprio is None else count("proprio_dim", proprio),
            action_dim=count("action_dim", meta.get("action_dim", ACTION_DIM)),
            view_names=names,
        )

    @classmethod
    def from_policy_dims(cls, dims: Any, source: str = "policy dims") -> DataSpec:
        """The spec a policy was trained on, from the dims its checkpoint saved (a
        :class:`~flip_rl.modules.policy.PolicyDims`, or any object with its fields: history, views,
        image_size, proprio_dim, embedding_dim, plan_horizon, num_points, action_dim), for code that holds a
        trained policy but not its store. The inverse of ``PolicyDims.from_spec``: horizon L = plan_horizon,
        num_points K, grid G = √K (the store tracks a G×G grid per view, so K must be a square); the view
        names are not saved (``()``). A missing or malformed field is an InputError naming ``source``."""
        fields = (
            "history",
            "views",
            "image_size",
            "proprio_dim",
            "embedding_dim",
            "plan_horizon",
            "num_points",
        )
        missing = [f for f in fields if not hasattr(dims, f)]
        if missing:
            raise InputError(
                f"{source}: {type(dims).__name__} has no {missing[0]!r}; expected {', '.join(fields)}"
            )
        num_points = dims.num_points
        if not _is_count(num_points):
            raise InputError(f"{source}: num_points={num_points!r}; expected an integer >= 1")
        grid = math.isqrt(int(num_points))
        if grid * grid != num_points:
            raise InputError(
                f"{source}: num_points={num_points}; expected a square (K = G² points of a G×G grid)"
            )
        meta = {
            "image_size": dims.image_size,
            "views": dims.views,
            "grid": grid,
            "horizon": dims.plan_horizon,
            "num_points": num_points,
            "embedding_dim": dims.embedding_dim,
            "proprio_dim": dims.proprio_dim,
            "action_dim": getattr(dims, "action_dim", ACTION_DIM),
        }
        return cls.from_meta(meta, dims.history, source)

    @classmethod
    def from_store(cls, store: Any, history: int | None = None, *, flows: bool = True) -> DataSpec:
        """From a clip store (an object with ``.meta``, e.g. a ClipStore) or the path of one; ``history``
        defaults to the h the store was opened for (its ``history``); ``flows`` as in :meth:`from_meta`."""
        if isinstance(store, str | os.PathLike):
            path = Path(store)
            if not (path / META_FILE).exists():
                raise InputError(
                    f"clip store {str(path)!r}: no {META_FILE} (expected a directory made by `flip-rl annotate`)"
                )
            store = ClipStore.open(path, check=False)
        meta = getattr(store, "meta", None)
        where = getattr(store, "path", None)
        source = f"clip store {str(where)!r} meta" if where is not None else "clip store meta"
        if meta is None:
            raise InputError(f"{source}: expected a store with a meta dict, got {type(store).__name__}")
        if history is None:
            history = getattr(store, "history", None)
            if history is None:
                raise InputError(f"{source}: give the history h (the store object does not say it)")
        return cls.from_meta(meta, history, source, flows=flows)


def _is_count(value: Any) -> bool:
    """An integer >= 1 (an int, or an integral float; not a bool)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return False
    try:
        return value == int(value) and value >= 1
    except (ValueError, OverflowError):
        return False
