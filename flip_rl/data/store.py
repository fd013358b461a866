"""The annotated-clip store: every step of every episode on disk, sampled as FLIP model samples.

    store = ClipStore.create(path, image_size=64, views=["agentview", "robot0_eye_in_hand"], grid=8, horizon=8)
    store.add_episode(rows, language="put the bowl on the plate", success=True)   # append-only
    store = ClipStore.open(path, history=2, future=8, action_horizon=16)         # reopening is instant
    batch = store.sample(32, split="train")   # TensorDict[32] in the model-sample layout (data/schema.py)
    rb = make_clip_buffer(path, history=2, future=8)   # the TorchRL TensorDictReplayBuffer underneath

On disk (``path/``): ``store.json`` (meta, tasks, episodes; the only file whose rewrite commits an episode
or a growth, written atomically; a kill at any moment leaves the store with its committed episodes only),
``rows/`` (a TorchRL ``LazyMemmapStorage``: one memory-mapped row per step, schema keys; ``rows.<capacity>/``
once the store grew past its first capacity, as store.json names it), ``language.safetensors`` (the
task × E embedding table: language is stored once per task, not per frame) and ``states/<episode>.npy``
(simulator states, when the episode had them; their size differs per scene, so they live beside the
fixed-shape rows). One writer at a time. Episodes are split into train/val when added: the first
``val_episodes_per_task`` episodes of each task are held out (or pass ``split=``). Action-free videos are
stored with ``action_mask`` False.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.storages import LazyMemmapStorage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

from flip_rl.config import DataConfig, PolicyConfig
from flip_rl.data.clips import PaddedClipSampler, clip_offsets, clip_rows
from flip_rl.data.language import make_language_encoder
from flip_rl.data.schema import (
    ACTION,
    ACTION_DIM,
    ACTION_MASK,
    DONE,
    EPISODE,
    FLOW_POINTS,
    FLOW_VISIBLE,
    FUTURE_PIXELS,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE,
    LANGUAGE_EMBEDDING,
    PIXELS,
    PROPRIO,
    SIM_STATE,
    STEP,
    SUCCESS,
    TASK_INDEX,
    grid_points,
)
from flip_rl.errors import InputError
from flip_rl.io import atomic_path, write_text_atomic

STORE_VERSION = 1
META_FILE = "store.json"
ROWS_DIR = "rows"
LANGUAGE_FILE = "language.safetensors"
STATES_DIR = "states"
SPLITS = ("train", "val")
HISTORY_VALID = ("history", "valid")


class StoreError(InputError):
    """A clip-store path that is missing, of another version, or incompatible with what is added to it."""


def _row_spec(meta: dict[str, Any]) -> dict[Any, tuple[tuple[int, ...], torch.dtype]]:
    """Per-row key → (shape, dtype) of a store with this meta."""
    v, s, k, lh = len(meta["views"]), meta["image_size"], meta["grid"] ** 2, meta["horizon"]
    return {
        PIXELS: ((v, 3, s, s), torch.uint8),
        PROPRIO: ((meta["proprio_dim"],), torch.float32),
        FLOW_POINTS: ((v, lh, k, 2), torch.float32),
        FLOW_VISIBLE: ((v, lh, k), torch.bool),
        ACTION: ((ACTION_DIM,), torch.float32),
        ACTION_MASK: ((), torch.bool),
        EPISODE: ((), torch.int64),
        STEP: ((), torch.int64),
        TASK_INDEX: ((), torch.int64),
        DONE: ((), torch.bool),
        SUCCESS: ((), torch.bool),
    }


def _language_of(rows: TensorDict) -> str | None:
    if LANGUAGE not in rows.keys():
        return None
    val = rows.get(LANGUAGE)
    if hasattr(val, "tolist"):
        val = val.tolist()
    while isinstance(val, (list, tuple)):
        if not val:
            return None
        val = val[0]
    return None if val is None else str(val)


def _take(column: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Rows of a (memory-mapped) column at an index tensor of any shape → rows.shape + column.shape[1:]."""
    flat = torch.index_select(column.as_subclass(torch.Tensor), 0, rows.reshape(-1))
    return flat.reshape(*rows.shape, *column.shape[1:])


class ClipStore:
    """An on-disk, append-only store of annotated episodes (see module docstring). Build with :meth:`create`,
    :meth:`open` or :meth:`open_or_create`; ``history``/``future``/``action_horizon`` set what :meth:`sample`
    returns (``future`` defaults to the flow horizon L)."""

    def __init__(
        self, path: Path, doc: dict[str, Any], history: int, future: int | None, action_horizon: int
    ):
        self.path = Path(path)
        self._doc = doc
        self.history = int(history)
        self.future = int(doc["meta"]["horizon"] if future is None else future)
        self.action_horizon = int(action_horizon)
        if self.history < 1 or self.future < 0 or self.action_horizon < 1:
            raise StoreError(
                f"history >= 1, future >= 0 and action_horizon >= 1 expected, got {self.history}, "
                f"{self.future}, {self.action_horizon}"
            )
        self._storage: LazyMemmapStorage | None = None
        self._committed_tasks = len(doc["tasks"])  # tasks in store.json (task_index adds in memory first)
        self._table: torch.Tensor | None = None
        self._samplers: dict[str | None, PaddedClipSampler] = {}
        self._encoder = None

    # -- construction -------------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        image_size: int,
        views: Iterable[str],
        grid: int,
        horizon: int,
        proprio_dim: int | None = None,
        language_encoder: str = DataConfig.language_encoder,
        val_episodes_per_task: int = DataConfig.val_episodes_per_task,
        capacity: int = 1024,
        history: int = DataConfig.history,
        future: int | None = None,
        action_horizon: int = PolicyConfig.action_horizon,
        **info: Any,
    ) -> ClipStore:
        """A new empty store at ``path`` (which must not hold a store yet). ``info`` goes into :attr:`meta`."""
        path = Path(path)
        if (path / META_FILE).exists():
            raise StoreError(f"{path} already holds a clip store; use ClipStore.open (or open_or_create)")
        views = [str(v) for v in views]
        for name, val in (("image_size", image_size), ("grid", grid), ("horizon", horizon)):
            if int(val) < 1:
                raise StoreError(f"clip store {name} must be >= 1, got {val}")
        if not views:
            raise StoreError("clip store needs at least one view name")
        meta = {
            "image_size": int(image_size),
            "views": views,
            "grid": int(grid),
            "horizon": int(horizon),
            "num_points": int(grid) ** 2,
            "proprio_dim": None if proprio_dim is None else int(proprio_dim),
            "embedding_dim": None,
            "language_encoder": str(language_encoder),
            "val_episodes_per_task": int(val_episodes_per_task),
            **info,
        }
        doc = {"version": STORE_VERSION, "meta": meta, "capacity": int(capacity), "num_rows": 0}
        doc.update(tasks=[], episodes=[])
        path.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path / META_FILE, json.dumps(doc, indent=1))
        return cls(path, doc, history, future, action_horizon)

    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        history: int = DataConfig.history,
        future: int | None = None,
        action_horizon: int = PolicyConfig.action_horizon,
    ) -> ClipStore:
        """Open an existing store (memory-maps the rows; reads nothing else)."""
        path = Path(path)
        meta_file = path / META_FILE
        if not meta_file.exists():
            raise StoreError(
                f"{path} is not a clip store (no {META_FILE}); build one with `flip-rl annotate`"
            )
        doc = json.loads(meta_file.read_text())
        if doc.get("version") != STORE_VERSION:
            raise StoreError(
                f"{path}: store version {doc.get('version')}, this flip_rl reads {STORE_VERSION}"
            )
        return cls(path, doc, history, future, action_horizon)

    @classmethod
    def open_or_create(cls, path: str | os.PathLike, **kwargs: Any) -> ClipStore:
        """Open ``path`` if it holds a store whose image size, views, grid and horizon match, else create it."""
        path = Path(path)
        open_kw = {k: kwargs[k] for k in ("history", "future", "action_horizon") if k in kwargs}
        if not (path / META_FILE).exists():
            return cls.create(path, **kwargs)
        store = cls.open(path, **open_kw)
        for key in ("image_size", "views", "grid", "horizon"):
            want = list(kwargs[key]) if key == "views" else kwargs.get(key)
            if want is not None and store.meta[key] != want:
                raise StoreError(f"{path}: existing store has {key}={store.meta[key]!r}, asked for {want!r}")
        return store

    # -- what is stored -----------------------------------------------------------------------------

    @property
    def meta(self) -> dict[str, Any]:
        """image_size, views, grid, horizon, num_points, embedding_dim, proprio_dim, language_encoder, ..."""
        return dict(self._doc["meta"])

    @property
    def tasks(self) -> list[dict[str, Any]]:
        """One dict per task: task_index, language_instruction (+ whatever the adder gave)."""
        return [dict(t) for t in self._doc["tasks"]]

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """One dict per episode: episode, task_index, start, length, split, success, has_action, source."""
        return [dict(e) for e in self._doc["episodes"]]

    @property
    def language_table(self) -> torch.Tensor:
        """n_tasks × E float32 embeddings, row i for task_index i."""
        if self._table is None:
            file = self.path / LANGUAGE_FILE
            self._table = load_file(str(file))["table"] if file.exists() else torch.zeros(0, 0)
        return self._table[: len(self._doc["tasks"])]

    def __len__(self) -> int:
        """Number of stored rows (steps)."""
        return int(self._doc["num_rows"])

    def episode_ids(self, split: str | None = None) -> list[int]:
        """Episode ids of ``split`` ("train", "val") or of all episodes (None)."""
        if split is not None and split not in SPLITS:
            raise StoreError(f"split must be one of {SPLITS} or None, got {split!r}")
        return [e["episode"] for e in self._doc["episodes"] if split is None or e["split"] == split]

    def num_frames(self, split: str | None = None) -> int:
        return sum(e["length"] for e in self._doc["episodes"] if split is None or e["split"] == split)

    def _episode_entry(self, eid: int) -> dict[str, Any]:
        eps = self._doc["episodes"]
        if not 0 <= int(eid) < len(eps):
            raise StoreError(f"episode {eid} not in store {self.path} (it has episodes 0..{len(eps) - 1})")
        return eps[int(eid)]

    def has_source(self, source: str) -> bool:
        """Whether an episode added with this ``source`` string is already stored (resumable annotation)."""
        return any(e.get("source") == source for e in self._doc["episodes"])

    def episode(self, eid: int) -> TensorDict:
        """Raw schema rows of episode ``eid`` → TensorDict[T] (a copy), with its language and states if any."""
        e = self._episode_entry(eid)
        rows = self.storage.get(slice(e["start"], e["start"] + e["length"])).clone()
        rows.set_non_tensor(LANGUAGE, self._doc["tasks"][e["task_index"]]["language_instruction"])
        state_file = self.path / STATES_DIR / f"{eid}.npy"
        if state_file.exists():
            rows.set(SIM_STATE, torch.from_numpy(np.load(state_file)))
        return rows

    # -- storage ------------------------------------------------------------------------------------

    @property
    def storage(self) -> LazyMemmapStorage:
        """The TorchRL ``LazyMemmapStorage`` holding the rows (memory-mapped from ``path/rows``)."""
        if self._storage is None:
            if len(self) == 0:
                raise StoreError(f"store {self.path} is empty: add an episode first")
            self._storage = self._load_storage(self.rows_dir, self._doc["capacity"], len(self))
        return self._storage

    @property
    def rows_dir(self) -> Path:
        """The directory of the rows' memory maps: ``rows/``, or ``rows.<capacity>/`` once the store grew
        (``store.json`` names it, so growing commits with the same atomic rewrite as an episode)."""
        return self.path / self._doc.get("rows_dir", ROWS_DIR)

    def _remove_stale_rows_dirs(self) -> None:
        """Row directories store.json does not name: a growth a kill interrupted, or one already replaced."""
        current = self.rows_dir.name
        for p in self.path.glob(f"{ROWS_DIR}*"):
            if p.is_dir() and p.name != current and (p.name == ROWS_DIR or p.name.startswith(ROWS_DIR + ".")):
                shutil.rmtree(p, ignore_errors=True)

    @staticmethod
    def _load_storage(rows_dir: Path, capacity: int, length: int) -> LazyMemmapStorage:
        storage = LazyMemmapStorage(capacity, scratch_dir=rows_dir, existsok=True)
        storage.loads(rows_dir)  # memory-maps in place (scratch_dir == path): no copy
        storage._len = length
        return storage

    @staticmethod
    def _write_storage_metadata(rows_dir: Path, length: int) -> None:
        # TorchRL's checkpoint metadata, so `storage.loads(rows_dir)` (and TorchRL tools) can map the rows
        doc = {"metadata": {}, "is_pytree": False, "len": int(length)}
        write_text_atomic(rows_dir / "storage_metadata.json", json.dumps(doc))

    def _ensure_capacity(self, needed: int, template: TensorDict) -> None:
        rows_dir = self.rows_dir
        cap = int(self._doc["capacity"])
        if self._storage is None and len(self) == 0:
            cap = max(cap, needed)
            shutil.rmtree(rows_dir, ignore_errors=True)  # leftovers of an uncommitted first episode
            self._storage = LazyMemmapStorage(cap, scratch_dir=rows_dir, existsok=True)
            self._storage.set(range(0, 1), template[:1], set_cursor=False)  # lay out the files
            self._storage._len = 0
            self._doc["capacity"] = cap
            return
        if needed <= cap:
            return
        # copy the committed rows into a new directory, then commit it by rewriting store.json: a kill at any
        # moment leaves store.json naming a complete directory (readers that mapped the old one keep it)
        new_cap = max(2 * cap, needed)
        self._remove_stale_rows_dirs()
        new_dir = self.path / f"{ROWS_DIR}.{new_cap}"
        grown = LazyMemmapStorage(new_cap, scratch_dir=new_dir, existsok=True)
        old = self.storage
        n = len(self)
        for a in range(0, n, 256):
            b = min(a + 256, n)
            grown.set(range(a, b), old.get(slice(a, b)), set_cursor=False)
        self._write_storage_metadata(new_dir, n)
        self._storage = None
        self._doc["capacity"] = new_cap
        self._doc["rows_dir"] = new_dir.name
        # (tasks that task_index added for the episode being added are committed with that episode)
        committed = {**self._doc, "tasks": self._doc["tasks"][: self._committed_tasks]}
        write_text_atomic(self.path / META_FILE, json.dumps(committed, indent=1))
        shutil.rmtree(rows_dir, ignore_errors=True)
        self._storage = self._load_storage(new_dir, new_cap, n)

    # -- adding -------------------------------------------------------------------------------------

    def task_index(self, language: str) -> int:
        """Index of the task with this instruction; a new task is added (its embedding computed) if needed."""
        for t in self._doc["tasks"]:
            if t["language_instruction"] == language:
                return int(t["task_index"])
        if self._encoder is None:
            self._encoder = make_language_encoder(self._doc["meta"]["language_encoder"])
        emb = self._encoder.encode([language]).float().reshape(1, -1)
        meta = self._doc["meta"]
        if meta["embedding_dim"] is None:
            meta["embedding_dim"] = int(emb.shape[1])
        table = torch.cat([self.language_table.reshape(-1, emb.shape[1]), emb], 0).contiguous()
        with atomic_path(self.path / LANGUAGE_FILE) as tmp:
            save_file({"table": table}, str(tmp))
        self._table = table
        index = len(self._doc["tasks"])
        self._doc["tasks"].append({"task_index": index, "language_instruction": language})
        return index

    def _normalise_rows(self, rows: TensorDict, eid: int, task: int, success: bool) -> TensorDict:
        meta = self._doc["meta"]
        t_len = int(rows.batch_size[0]) if rows.batch_dims else 0
        if rows.batch_dims != 1 or t_len < 1:
            raise StoreError(f"episode rows must be a TensorDict[T] with T >= 1, got batch {rows.batch_size}")
        if meta["proprio_dim"] is None:
            meta["proprio_dim"] = int(rows.get(PROPRIO).shape[-1]) if PROPRIO in rows.keys(True) else 1
        spec = _row_spec(meta)
        keys = rows.keys(include_nested=True)
        for key in (PIXELS, FLOW_POINTS, FLOW_VISIBLE):
            if key not in keys:
                raise StoreError(f"episode rows lack {key!r} (annotate them first)")
        out = TensorDict(batch_size=[t_len])
        for key in (PIXELS, FLOW_POINTS, FLOW_VISIBLE, PROPRIO, ACTION):
            shape, dtype = spec[key]
            if key not in keys:
                out.set(key, torch.zeros(t_len, *shape, dtype=dtype))
                continue
            val = torch.as_tensor(rows.get(key))
            if tuple(val.shape[1:]) != shape:
                raise StoreError(
                    f"episode rows {key!r} have shape {tuple(val.shape[1:])} per step, this store expects "
                    f"{shape} (meta: {meta['image_size']} px, views {meta['views']}, grid {meta['grid']}, "
                    f"horizon {meta['horizon']}, proprio {meta['proprio_dim']})"
                )
            if key == PIXELS and val.dtype != torch.uint8:
                raise StoreError(f"episode rows {PIXELS!r} must be uint8, got {val.dtype}")
            out.set(key, val.to(dtype))
        has_action = ACTION in keys
        if ACTION_MASK in keys:
            mask = torch.as_tensor(rows.get(ACTION_MASK)).reshape(t_len).bool()
        else:
            mask = torch.full((t_len,), has_action)
        out.set(ACTION_MASK, mask)
        out.set(EPISODE, torch.full((t_len,), eid, dtype=torch.int64))
        out.set(STEP, torch.arange(t_len, dtype=torch.int64))
        out.set(TASK_INDEX, torch.full((t_len,), task, dtype=torch.int64))
        done = torch.zeros(t_len, dtype=torch.bool)
        done[-1] = True
        out.set(DONE, done)
        if SUCCESS in keys:
            succ = torch.as_tensor(rows.get(SUCCESS)).reshape(t_len).bool()
        else:
            succ = torch.zeros(t_len, dtype=torch.bool)
            succ[-1] = bool(success)
        out.set(SUCCESS, succ)
        return out

    def add_episode(
        self,
        rows: TensorDict,
        *,
        language: str | None = None,
        success: bool | None = None,
        split: str | None = None,
        source: str | None = None,
        **info: Any,
    ) -> int:
        """Append one annotated episode (TensorDict[T] of schema rows; needs PIXELS and the two FLOW keys).

        ``language`` defaults to the rows' ``language_instruction``; ``success`` to any row's SUCCESS;
        ``split`` to "val" while its task has fewer than ``val_episodes_per_task`` val episodes;
        ``source`` names where it came from (``has_source`` skips it on a rerun). Returns the episode id.
        """
        language = language if language is not None else _language_of(rows)
        if not language:
            raise StoreError(
                "add_episode needs a language instruction (language=... or rows['language_instruction'])"
            )
        if split is not None and split not in SPLITS:
            raise StoreError(f"split must be one of {SPLITS}, got {split!r}")
        if success is None:
            success = bool(torch.as_tensor(rows.get(SUCCESS)).any()) if SUCCESS in rows.keys() else False
        eid = len(self._doc["episodes"])
        task = self.task_index(language)
        out = self._normalise_rows(rows, eid, task, bool(success))
        if split is None:
            n_val = sum(1 for e in self._doc["episodes"] if e["task_index"] == task and e["split"] == "val")
            split = "val" if n_val < self._doc["meta"]["val_episodes_per_task"] else "train"
        start, t_len = len(self), out.batch_size[0]
        self._ensure_capacity(start + t_len, out)
        storage = self.storage if self._storage is None else self._storage
        storage.set(range(start, start + t_len), out, set_cursor=False)
        storage._len = start + t_len
        has_states = SIM_STATE in rows.keys(True)
        if has_states:
            (self.path / STATES_DIR).mkdir(exist_ok=True)
            with atomic_path(self.path / STATES_DIR / f"{eid}.npy") as tmp:
                with open(tmp, "wb") as f:
                    np.save(f, torch.as_tensor(rows.get(SIM_STATE)).numpy())
        entry = {
            "episode": eid,
            "task_index": task,
            "start": start,
            "length": int(t_len),
            "split": split,
            "success": bool(success),
            "has_action": bool(out.get(ACTION_MASK).any()),
            "has_states": has_states,
            "source": source,
            **info,
        }
        self._doc["episodes"].append(entry)
        self._doc["num_rows"] = start + t_len
        self._write_storage_metadata(self.rows_dir, start + t_len)
        write_text_atomic(self.path / META_FILE, json.dumps(self._doc, indent=1))  # commits the episode
        self._committed_tasks = len(self._doc["tasks"])
        self._samplers.clear()
        return eid

    # -- sampling -----------------------------------------------------------------------------------

    def sampler(self, split: str | None = "train") -> PaddedClipSampler:
        """The clip sampler of ``split`` (over its episodes' frames)."""
        if split not in self._samplers:
            episodes = None if split is None else self.episode_ids(split)
            if episodes is not None and not episodes:
                raise StoreError(f"store {self.path} has no {split!r} episodes")
            self._samplers[split] = PaddedClipSampler(
                history=self.history, future=self.future, episodes=episodes
            )
        return self._samplers[split]

    def sample(
        self, batch_size: int, split: str | None = "train", generator: torch.Generator | None = None
    ) -> TensorDict:
        """``batch_size`` model samples (layout of flip_rl/data/schema.py), current frames drawn uniformly over
        the split's frames. Besides the schema keys: ``episode``/``step`` of frame t and ``("history","valid")``
        (B×h, False where the history is padding before the first frame)."""
        storage = self.storage
        current, start, stop = self.sampler(split).sample_current(storage, int(batch_size), generator)
        h, f, ta = self.history, self.future, self.action_horizon
        rows = clip_rows(current, start, stop, clip_offsets(h, f))  # B×(h+F)
        data = storage._storage
        b = current.shape[0]
        pixels = _take(data.get(PIXELS), rows)  # B×(h+F)×V×3×H×W
        act_rows = clip_rows(current, start, stop, torch.arange(ta))
        in_episode = (current[:, None] + torch.arange(ta)[None]) <= stop[:, None]
        task = _take(data.get(TASK_INDEX), current)
        raw_hist = current[:, None] + clip_offsets(h, 0)[None]
        out = TensorDict(
            {
                HISTORY_PIXELS: pixels[:, :h],
                HISTORY_PROPRIO: _take(data.get(PROPRIO), rows[:, :h]),
                HISTORY_VALID: raw_hist >= start[:, None],
                FUTURE_PIXELS: pixels[:, h:],
                FLOW_POINTS: _take(data.get(FLOW_POINTS), current),
                FLOW_VISIBLE: _take(data.get(FLOW_VISIBLE), current),
                LANGUAGE_EMBEDDING: self.language_table[task],
                ACTION: _take(data.get(ACTION), act_rows),
                ACTION_MASK: _take(data.get(ACTION_MASK), act_rows) & in_episode,
                TASK_INDEX: task,
                EPISODE: _take(data.get(EPISODE), current),
                STEP: _take(data.get(STEP), current),
            },
            batch_size=[b],
        )
        return out

    def buffer(
        self, split: str | None = "train", clips_per_batch: int | None = None
    ) -> TensorDictReplayBuffer:
        """A read-only TorchRL ``TensorDictReplayBuffer`` over this store's storage whose ``sample()`` returns
        ``clips × (history + future)`` raw rows (reshape to ``[clips, history + future]``)."""
        batch = None if clips_per_batch is None else clips_per_batch * (self.history + self.future)
        return TensorDictReplayBuffer(
            storage=self.storage,
            sampler=self.sampler(split),
            writer=ImmutableDatasetWriter(),
            batch_size=batch,
        )


def make_clip_buffer(
    path: str | os.PathLike,
    *,
    history: int = DataConfig.history,
    future: int | None = None,
    split: str | None = "train",
    clips_per_batch: int | None = None,
) -> TensorDictReplayBuffer:
    """The clip store at ``path`` as a TorchRL ``TensorDictReplayBuffer`` (``LazyMemmapStorage`` +
    :class:`~flip_rl.data.clips.PaddedClipSampler`); ``rb.sample()`` gives ``clips × (history + future)`` rows
    of whole, edge-padded clips, clip-major. For model samples use :meth:`ClipStore.sample`."""
    return ClipStore.open(path, history=history, future=future).buffer(split, clips_per_batch)


# -- synthetic stores for tests and benchmarks ------------------------------------------------------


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


__all__ = [
    "ClipStore",
    "StoreError",
    "make_clip_buffer",
    "synthetic_episode",
    "write_synthetic_store",
]


def open_store(store: Any, cfg: Any = None) -> Any:
    """A :class:`ClipStore` from a path, opened for ``cfg``'s history h, flow horizon L and action horizon Ta
    (a :class:`~flip_rl.config.FlipConfig`; store defaults when None); a store object passes through."""
    if store is None:
        raise InputError("--store: this command needs a clip store (make one with `flip-rl annotate`)")
    if not isinstance(store, str | os.PathLike):
        return store
    path = Path(store)
    if not (path / META_FILE).exists():
        raise InputError(
            f"clip store {str(path)!r}: no such store (expected a directory made by `flip-rl annotate`)"
        )
    kwargs = {}
    if cfg is not None:
        kwargs = {
            "history": cfg.data.history,
            "future": cfg.annotate.horizon,
            "action_horizon": cfg.policy.action_horizon,
        }
    return ClipStore.open(path, **kwargs)
