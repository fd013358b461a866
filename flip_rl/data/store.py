"""The annotated-clip store: every step of every episode on disk, sampled as FLIP model samples.

    store = ClipStore.create(path, image_size=64, views=["agentview", "robot0_eye_in_hand"], grid=8, horizon=8)
    store.add_episode(rows, language="put the bowl on the plate", success=True)   # append-only
    store = ClipStore.open(path, history=2, future=8, action_horizon=16)         # reopening is instant
    batch = store.sample(32, split="train")   # TensorDict[32] in the model-sample layout (data/schema.py)
    rb = make_clip_buffer(path, history=2, future=8)   # the TorchRL TensorDictReplayBuffer underneath
    report = store.verify()                   # every committed episode against its checksums

On disk (``path/``): ``store.json`` (meta, tasks, episodes, and a checksum of all of it; the only file whose
rewrite commits an episode or a growth, written atomically; a kill at any moment leaves the store with its
committed episodes only), ``rows/`` (a TorchRL ``LazyMemmapStorage``: one memory-mapped row per step, schema
keys, disk space reserved for the whole capacity; ``rows.<capacity>/`` once the store grew past its first
capacity, as store.json names it), ``language.safetensors`` (the task × E embedding table: language is stored
once per task, not per frame), ``states/<episode>.npy`` (simulator states, when the episode had them; their
size differs per scene, so they live beside the fixed-shape rows) and ``writer.lock``.

Faults. One writer at a time: every write (``create``, ``add_episode``, ``task_index``, growth, ``drop_episode``)
holds an exclusive ``flock`` on ``writer.lock`` (the kernel drops it when its process dies, SIGKILL included)
and first re-reads the committed state, so a second writer waits (or, with ``wait=False``, raises
:class:`~flip_rl.errors.BusyError`) and then appends on top. Readers never take the lock and see the state
committed when they opened (``refresh()`` picks up newer episodes). Opening checks store.json against its
checksum and structure and every rows file's size against the committed shape and capacity. Each episode
records a crc32 of its rows per key (and of its states file, each task of its embedding row): ``verify()``
(``flip-rl verify STORE``) checks them all, ``episode(..., verify=True)`` / ``sample(..., verify=True)`` check
what they read (``ClipStore.open(..., verify=True)`` makes that the default), states and embeddings are always
checked. A damaged episode can be dropped (``drop_episode``) without touching the others; annotating its
source again re-adds it. An append that fails (disk full, ``ulimit -f``) leaves the store as it was, with one
:class:`StoreError`. Episodes are split into train/val when added: the first ``val_episodes_per_task``
episodes of each task are held out (or pass ``split=``). Action-free videos are stored with ``action_mask``
False.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import io
import json
import math
import os
import re
import shutil
import sys
import zlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.storages import LazyMemmapStorage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter
from tqdm import tqdm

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
)
from flip_rl.errors import InputError
from flip_rl.io import atomic_path, describe_io_error, exclusive_lock, reserve_file, write_text_atomic

STORE_VERSION = 1
META_FILE = "store.json"
ROWS_DIR = "rows"
LANGUAGE_FILE = "language.safetensors"
STATES_DIR = "states"
LOCK_FILE = "writer.lock"
SPLITS = ("train", "val")
HISTORY_VALID = ("history", "valid")
DEFAULT_CLIPS_PER_BATCH = 32
_DOC_KEYS = {"version", "meta", "capacity", "num_rows", "tasks", "episodes", "rows_dir", "checksum"}
_ROWS_DIR_NAME = re.compile(rf"^{ROWS_DIR}(\.[0-9]+)?$")


class StoreError(InputError):
    """A clip-store path that is missing, damaged, of another version, or incompatible with what is added."""


class StoreDamagedError(StoreError):
    """Rows read from the store do not match the checksums committed with them; ``episodes`` lists them."""

    def __init__(self, message: str, episodes: Iterable[int] = ()):
        super().__init__(message)
        self.episodes = sorted(int(e) for e in episodes)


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


def _key_name(key: Any) -> str:
    """A row key as the path of its file under the rows directory, without ``.memmap``: ``obs/pixels``."""
    return "/".join(key) if isinstance(key, tuple) else str(key)


def _row_bytes(shape: tuple[int, ...], dtype: torch.dtype) -> int:
    return math.prod(shape) * torch.empty((), dtype=dtype).element_size()


def _crc(data: Any) -> int:
    """crc32 of a tensor's / array's / buffer's bytes."""
    if isinstance(data, torch.Tensor):
        data = data.contiguous().numpy()
    if isinstance(data, np.ndarray):
        data = np.ascontiguousarray(data).view(np.uint8)
    return zlib.crc32(data) & 0xFFFFFFFF


def _doc_checksum(doc: dict[str, Any]) -> int:
    body = {k: v for k, v in doc.items() if k != "checksum"}
    return zlib.crc32(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()) & 0xFFFFFFFF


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


def _validate_doc(meta_file: Path, doc: Any) -> None:
    """Raise a StoreError naming ``meta_file`` unless ``doc`` is a complete, self-consistent store.json."""

    def need(ok: bool, what: str) -> None:
        if not ok:
            raise StoreError(f"{meta_file}: damaged ({what}); restore it from a copy, or rebuild the store")

    def is_int(x: Any, low: int = 0) -> bool:
        return isinstance(x, int) and not isinstance(x, bool) and x >= low

    need(isinstance(doc, dict), "not a JSON object")
    if "checksum" in doc:
        need(doc["checksum"] == _doc_checksum(doc), "its content does not match its checksum")
    else:  # written before checksums: only if nothing in it carries one
        need(set(doc) <= _DOC_KEYS, f"unknown keys {sorted(set(doc) - _DOC_KEYS)}")
        stamped = any(isinstance(e, dict) and "crc32" in e for e in doc.get("episodes", []) or [])
        need(not stamped, "its checksum is missing")
    if doc.get("version") != STORE_VERSION:
        raise StoreError(
            f"{meta_file.parent}: store version {doc.get('version')}, this flip_rl reads {STORE_VERSION}"
        )
    meta = doc.get("meta")
    need(isinstance(meta, dict), "no meta")
    for key in ("image_size", "grid", "horizon"):
        need(is_int(meta.get(key), 1), f"meta.{key} is not an integer >= 1")
    views = meta.get("views")
    need(isinstance(views, list) and views and all(isinstance(v, str) for v in views), "meta.views")
    for key in ("proprio_dim", "embedding_dim"):
        need(meta.get(key) is None or is_int(meta.get(key), 1), f"meta.{key} is not None or an integer >= 1")
    need(isinstance(meta.get("language_encoder"), str), "meta.language_encoder")
    need(is_int(meta.get("val_episodes_per_task")), "meta.val_episodes_per_task")
    need(is_int(doc.get("capacity")) and is_int(doc.get("num_rows")), "capacity / num_rows")
    need(doc["num_rows"] <= doc["capacity"], f"num_rows {doc['num_rows']} > capacity {doc['capacity']}")
    rows_dir = doc.get("rows_dir", ROWS_DIR)
    need(isinstance(rows_dir, str) and bool(_ROWS_DIR_NAME.match(rows_dir)), f"rows_dir {rows_dir!r}")
    tasks, episodes = doc.get("tasks"), doc.get("episodes")
    need(isinstance(tasks, list) and isinstance(episodes, list), "tasks / episodes are not lists")
    for i, t in enumerate(tasks):
        need(isinstance(t, dict) and t.get("task_index") == i, f"task {i}: task_index")
        need(isinstance(t.get("language_instruction"), str), f"task {i}: language_instruction")
    row = 0
    for i, e in enumerate(episodes):
        need(isinstance(e, dict) and e.get("episode") == i, f"episode {i}: id")
        need(e.get("start") == row, f"episode {i}: start {e.get('start')}, its rows begin at {row}")
        need(is_int(e.get("length"), 1), f"episode {i}: length")
        need(is_int(e.get("task_index")) and e["task_index"] < len(tasks), f"episode {i}: task_index")
        need(e.get("split") in SPLITS, f"episode {i}: split {e.get('split')!r}")
        if "crc32" in e:
            need(isinstance(e["crc32"], dict), f"episode {i}: crc32")
        row += e["length"]
    need(row == doc["num_rows"], f"episodes hold {row} rows, num_rows says {doc['num_rows']}")
    if row:
        need(meta.get("proprio_dim") is not None and meta.get("embedding_dim") is not None, "meta dims")


def _read_doc(path: Path) -> tuple[dict[str, Any], tuple[int, int, int]]:
    """store.json, validated, and the (inode, mtime, size) it was read at."""
    meta_file = path / META_FILE
    try:
        with open(meta_file, "rb") as f:
            st = os.fstat(f.fileno())
            raw = f.read()
    except FileNotFoundError:
        raise StoreError(
            f"{path} is not a clip store (no {META_FILE}); build one with `flip-rl annotate`"
        ) from None
    try:
        doc = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StoreError(f"{meta_file}: damaged (not valid JSON: {e}); restore it from a copy") from None
    _validate_doc(meta_file, doc)
    return doc, (st.st_ino, st.st_mtime_ns, st.st_size)


def _check_rows_files(rows_dir: Path, meta: dict[str, Any], capacity: int) -> list[str]:
    """Problems of the rows files of a store with this meta and capacity: missing, or of another size."""
    problems = []
    for key, (shape, dtype) in _row_spec(meta).items():
        file = rows_dir / f"{_key_name(key)}.memmap"
        expected = capacity * _row_bytes(shape, dtype)
        try:
            size = file.stat().st_size
        except FileNotFoundError:
            problems.append(f"{file}: missing (expected {expected} bytes)")
            continue
        if size != expected:
            problems.append(
                f"{file}: {size} bytes, expected {expected} ({capacity} rows of {list(shape)} {dtype})"
            )
    return problems


@dataclasses.dataclass
class VerifyReport:
    """What :meth:`ClipStore.verify` found: per damaged episode id what is wrong, episodes without recorded
    checksums (added before checksums existed), problems of whole files, and the episodes and bytes checked."""

    damaged: dict[int, list[str]] = dataclasses.field(default_factory=dict)
    unchecked: list[int] = dataclasses.field(default_factory=list)
    files: list[str] = dataclasses.field(default_factory=list)
    checked: int = 0
    bytes: int = 0

    @property
    def ok(self) -> bool:
        return not self.damaged and not self.files


class _StoreWriter(ImmutableDatasetWriter):
    """The writer of a clip store's replay buffer: appending goes through ``ClipStore.add_episode``."""

    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def _refuse(self) -> None:
        raise StoreError(
            f"this replay buffer reads the clip store {self.path}; append whole episodes with "
            f"ClipStore.open({str(self.path)!r}).add_episode(rows, language=...) (locked and atomic), "
            "not rb.add / rb.extend"
        )

    def add(self, data: Any) -> Any:
        self._refuse()

    def extend(self, data: Any) -> Any:
        self._refuse()


class ClipStore:
    """An on-disk, append-only store of annotated episodes (see module docstring). Build with :meth:`create`,
    :meth:`open` or :meth:`open_or_create`; ``history``/``future``/``action_horizon`` set what :meth:`sample`
    returns (``future`` defaults to the flow horizon L); ``wait`` whether a write waits for another writer;
    ``verify`` the default of :meth:`sample` / :meth:`episode`'s ``verify``."""

    def __init__(
        self,
        path: Path,
        doc: dict[str, Any],
        history: int,
        future: int | None,
        action_horizon: int,
        *,
        stamp: tuple[int, int, int] | None = None,
        wait: bool = True,
        verify: bool = False,
    ):
        self.path = Path(path)
        self._doc = doc
        self._stamp = stamp
        self.history = int(history)
        self.future = int(doc["meta"]["horizon"] if future is None else future)
        self.action_horizon = int(action_horizon)
        self.wait = bool(wait)
        self.verify_reads = bool(verify)
        if self.history < 1 or self.future < 0 or self.action_horizon < 1:
            raise StoreError(
                f"history >= 1, future >= 0 and action_horizon >= 1 expected, got {self.history}, "
                f"{self.future}, {self.action_horizon}"
            )
        self._storage: LazyMemmapStorage | None = None
        self._committed_tasks = len(doc["tasks"])  # tasks in store.json (task_index adds in memory first)
        self._table: torch.Tensor | None = None
        self._samplers: dict[tuple[str | None, tuple[int, ...] | None], PaddedClipSampler] = {}
        self._encoder = None
        self._verified: set[int] = set()

    # -- the writer lock ----------------------------------------------------------------------------

    @staticmethod
    @contextlib.contextmanager
    def writer(path: str | os.PathLike, *, wait: bool = True, what: str | None = None) -> Iterator[None]:
        """Hold the exclusive writer lock of the store at ``path`` (made if missing) for the ``with`` body.

        Re-entrant in a process; a second process waits, printing what it waits for on stderr (``wait``),
        or gets a :class:`~flip_rl.errors.BusyError`. The lock dies with its process."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        what = what or " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300] or "python"

        def say(holder: str) -> None:
            print(f"clip store {path}: waiting for the writer lock, held by {holder}", file=sys.stderr)

        def busy(holder: str) -> str:
            return f"clip store {path} is being written by {holder}; wait for it (run without --no-wait)"

        with exclusive_lock(path / LOCK_FILE, what, wait=wait, on_wait=say, on_busy=busy):
            yield

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """The writer lock, with this object brought up to the committed state first."""
        with ClipStore.writer(self.path, wait=self.wait):
            self._sync()
            yield

    def _sync(self) -> None:
        """Re-read store.json if another writer (or another object) committed since this one read it."""
        try:
            st = os.stat(self.path / META_FILE)
        except FileNotFoundError:
            raise StoreError(f"{self.path}: {META_FILE} disappeared") from None
        if (st.st_ino, st.st_mtime_ns, st.st_size) != self._stamp:
            self._reload()

    def _reload(self) -> None:
        doc, stamp = _read_doc(self.path)
        self._doc, self._stamp = doc, stamp
        self._committed_tasks = len(doc["tasks"])
        self._storage, self._table = None, None
        self._samplers.clear()

    def refresh(self) -> ClipStore:
        """Pick up what writers committed since this store was opened (readers see a fixed state until then)."""
        self._reload()
        if len(self):
            self._check_files()
        return self

    def _commit(self, doc: dict[str, Any]) -> None:
        """Write ``doc`` as store.json (atomic rename: the commit point) and remember its stamp."""
        doc["checksum"] = _doc_checksum(doc)
        write_text_atomic(self.path / META_FILE, json.dumps(doc, indent=1))
        st = os.stat(self.path / META_FILE)
        self._stamp = (st.st_ino, st.st_mtime_ns, st.st_size)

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
        wait: bool = True,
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
        with cls.writer(path, wait=wait):
            if (path / META_FILE).exists():  # another writer created it while this one waited
                raise StoreError(f"{path} already holds a clip store; use ClipStore.open (or open_or_create)")
            store = cls(path, doc, history, future, action_horizon, wait=wait)
            store._commit(doc)
        return store

    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        history: int = DataConfig.history,
        future: int | None = None,
        action_horizon: int = PolicyConfig.action_horizon,
        *,
        wait: bool = True,
        verify: bool = False,
        check: bool = True,
    ) -> ClipStore:
        """Open an existing store: reads and checks store.json and the rows files' sizes (``check=False``
        skips the sizes, for :meth:`verify` of a damaged store), memory-maps the rows on first use."""
        path = Path(path)
        doc, stamp = _read_doc(path)
        store = cls(path, doc, history, future, action_horizon, stamp=stamp, wait=wait, verify=verify)
        if check and len(store):
            store._check_files()
        return store

    @classmethod
    def open_or_create(cls, path: str | os.PathLike, **kwargs: Any) -> ClipStore:
        """Open ``path`` if it holds a store whose image size, views, grid and horizon match, else create it."""
        path = Path(path)
        open_kw = {k: kwargs[k] for k in ("history", "future", "action_horizon", "wait") if k in kwargs}
        with cls.writer(path, wait=kwargs.get("wait", True)):
            if not (path / META_FILE).exists():
                return cls.create(path, **kwargs)
        store = cls.open(path, **open_kw)
        for key in ("image_size", "views", "grid", "horizon"):
            want = list(kwargs[key]) if key == "views" else kwargs.get(key)
            if want is not None and store.meta[key] != want:
                raise StoreError(f"{path}: existing store has {key}={store.meta[key]!r}, asked for {want!r}")
        return store

    def _check_files(self) -> None:
        problems = _check_rows_files(self.rows_dir, self._doc["meta"], int(self._doc["capacity"]))
        if problems:
            raise StoreError(
                f"clip store {self.path} is damaged: {problems[0]}"
                + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
                + f"; `flip-rl verify {self.path}` lists the damaged episodes (--drop drops them)"
            )

    # -- what is stored -----------------------------------------------------------------------------

    @property
    def meta(self) -> dict[str, Any]:
        """image_size, views, grid, horizon, num_points, embedding_dim, proprio_dim, language_encoder, ..."""
        return dict(self._doc["meta"])

    @property
    def tasks(self) -> list[dict[str, Any]]:
        """One dict per task: task_index, language_instruction (+ whatever the adder gave)."""
        return [{k: v for k, v in t.items() if k != "crc32"} for t in self._doc["tasks"]]

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """One dict per episode id (position = id): episode, task_index, start, length, split, success,
        has_action, source, crc32; a dropped episode also has ``dropped`` (why)."""
        return [dict(e) for e in self._doc["episodes"]]

    @property
    def language_table(self) -> torch.Tensor:
        """n_tasks × E float32 embeddings, row i for task_index i (checked against the tasks' checksums)."""
        if self._table is None:
            self._table = self._load_table()
        return self._table[: len(self._doc["tasks"])]

    def _load_table(self) -> torch.Tensor:
        file = self.path / LANGUAGE_FILE
        tasks = self._doc["tasks"][: self._committed_tasks]
        if not file.exists():
            if tasks:
                raise StoreError(f"{file}: missing (the store has {len(tasks)} tasks)")
            return torch.zeros(0, 0)
        try:
            table = load_file(str(file))["table"]
        except Exception as e:  # safetensors raises several types on damaged files
            raise StoreError(f"{file}: damaged ({type(e).__name__}: {e})") from None
        dim = self._doc["meta"]["embedding_dim"]
        if table.ndim != 2 or table.dtype != torch.float32 or table.shape[0] < len(tasks):
            raise StoreError(f"{file}: damaged (table {list(table.shape)} {table.dtype}, {len(tasks)} tasks)")
        if dim is not None and tasks and table.shape[1] != dim:
            raise StoreError(f"{file}: damaged (embeddings of size {table.shape[1]}, store.json says {dim})")
        for i, t in enumerate(tasks):
            if "crc32" in t and _crc(table[i]) != t["crc32"]:
                raise StoreError(f"{file}: damaged (task {i}'s embedding does not match its checksum)")
        return table

    def __len__(self) -> int:
        """Number of stored rows (steps), dropped episodes' included."""
        return int(self._doc["num_rows"])

    def episode_ids(self, split: str | None = None) -> list[int]:
        """Episode ids of ``split`` ("train", "val") or of all episodes (None); dropped ones left out."""
        if split is not None and split not in SPLITS:
            raise StoreError(f"split must be one of {SPLITS} or None, got {split!r}")
        return [
            e["episode"]
            for e in self._doc["episodes"]
            if not e.get("dropped") and (split is None or e["split"] == split)
        ]

    def num_frames(self, split: str | None = None) -> int:
        """Frames of the (not dropped) episodes of ``split`` (all when None)."""
        return sum(self._doc["episodes"][e]["length"] for e in self.episode_ids(split))

    def _episode_entry(self, eid: int) -> dict[str, Any]:
        eps = self._doc["episodes"]
        if not 0 <= int(eid) < len(eps):
            raise StoreError(f"episode {eid} not in store {self.path} (it has episodes 0..{len(eps) - 1})")
        e = eps[int(eid)]
        if e.get("dropped"):
            again = f"; re-annotate its source {e['source']} to add it again" if e.get("source") else ""
            raise StoreError(f"episode {eid} of store {self.path} was dropped ({e['dropped']}){again}")
        return e

    def has_source(self, source: str) -> bool:
        """Whether an episode added with this ``source`` string is stored and not dropped (resumable
        annotation: a rerun skips it, and re-adds a dropped one)."""
        return any(e.get("source") == source and not e.get("dropped") for e in self._doc["episodes"])

    def episode(self, eid: int, verify: bool | None = None) -> TensorDict:
        """Raw schema rows of episode ``eid`` → TensorDict[T] (a copy), with its language and states if any.
        ``verify`` (default: the store's) checks the rows read against the episode's checksums."""
        e = self._episode_entry(eid)
        view = self.storage.get(slice(e["start"], e["start"] + e["length"]))
        if self.verify_reads if verify is None else verify:  # the bytes as stored, before decoding
            columns = {k: view.get(k).as_subclass(torch.Tensor) for k in _row_spec(self._doc["meta"])}
            bad = self._mismatches(e, columns)
            if bad:
                raise self._damaged({int(eid): bad})
            self._verified.add(int(eid))
        rows = view.clone()
        rows.set_non_tensor(LANGUAGE, self._doc["tasks"][e["task_index"]]["language_instruction"])
        if e.get("has_states", (self.path / STATES_DIR / f"{eid}.npy").exists()):
            rows.set(SIM_STATE, torch.from_numpy(self._read_states(e)))
        return rows

    def _states_problem(self, e: dict[str, Any]) -> tuple[str | None, np.ndarray | None]:
        """(what is wrong with episode entry ``e``'s states file or None, the states if readable)."""
        file = self.path / STATES_DIR / f"{e['episode']}.npy"
        try:
            raw = file.read_bytes()
        except FileNotFoundError:
            return f"{file}: missing", None
        if "states_crc32" in e and _crc(raw) != e["states_crc32"]:
            return f"{file}: changed (does not match its checksum)", None
        try:
            states = np.load(io.BytesIO(raw), allow_pickle=False)
        except Exception as ex:  # numpy raises several types on damaged files
            return f"{file}: unreadable ({type(ex).__name__}: {ex})", None
        if states.ndim < 1 or states.shape[0] != e["length"]:
            return f"{file}: {list(states.shape)} states for an episode of {e['length']} steps", None
        return None, states

    def _read_states(self, e: dict[str, Any]) -> np.ndarray:
        problem, states = self._states_problem(e)
        if problem:
            raise self._damaged({e["episode"]: [problem]})
        return states

    def _mismatches(self, e: dict[str, Any], columns: dict[Any, torch.Tensor]) -> list[str]:
        """What of episode entry ``e``'s rows (``columns``: key → its T rows) differs from its checksums."""
        sums = e.get("crc32")
        if not sums:
            return []
        bad = []
        for key, val in columns.items():
            name = _key_name(key)
            if name in sums and _crc(val) != sums[name]:
                rows = f"rows {e['start']}..{e['start'] + e['length'] - 1}"
                bad.append(f"{self.rows_dir / name}.memmap: {rows} changed (do not match their checksum)")
        return bad

    def _damaged(self, damaged: dict[int, list[str]]) -> StoreDamagedError:
        ids = sorted(damaged)
        first = damaged[ids[0]][0]
        return StoreDamagedError(
            f"clip store {self.path}: episode(s) {ids} damaged ({first}); "
            f"`flip-rl verify {self.path} --drop` drops them, re-annotating their sources adds them again",
            ids,
        )

    # -- storage ------------------------------------------------------------------------------------

    @property
    def storage(self) -> LazyMemmapStorage:
        """The TorchRL ``LazyMemmapStorage`` holding the rows (memory-mapped from ``path/rows``)."""
        if self._storage is None:
            if len(self) == 0:
                raise StoreError(f"store {self.path} is empty: add an episode first")
            if not self.rows_dir.is_dir():  # a writer grew the store since this one read store.json
                self._reload()
            self._check_files()
            self._storage = self._load_storage(
                self.rows_dir, self._doc["meta"], int(self._doc["capacity"]), len(self)
            )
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
            if p.is_dir() and p.name != current and _ROWS_DIR_NAME.match(p.name):
                shutil.rmtree(p, ignore_errors=True)

    @staticmethod
    def _load_storage(rows_dir: Path, meta: dict[str, Any], capacity: int, length: int) -> LazyMemmapStorage:
        """Memory-map the rows files with the shapes store.json commits (not the files' own metadata)."""
        columns = {}
        for key, (shape, dtype) in _row_spec(meta).items():
            file = rows_dir / f"{_key_name(key)}.memmap"
            columns[key] = MemoryMappedTensor.from_filename(file, dtype, (capacity, *shape))
        data = TensorDict(batch_size=[capacity])
        for key, val in columns.items():
            data.set(key, val)
        storage = LazyMemmapStorage(capacity, scratch_dir=rows_dir, existsok=True)
        storage._storage = data
        storage.initialized = True
        storage._len = length
        return storage

    @staticmethod
    def _write_storage_metadata(rows_dir: Path, length: int) -> None:
        # TorchRL's checkpoint metadata, so TorchRL tools (`storage.loads(rows_dir)`) can map the rows
        doc = {"metadata": {}, "is_pytree": False, "len": int(length)}
        write_text_atomic(rows_dir / "storage_metadata.json", json.dumps(doc))

    def _lay_out(self, rows_dir: Path, capacity: int, template: TensorDict) -> LazyMemmapStorage:
        """New rows files for ``capacity`` rows in ``rows_dir``, their disk space reserved."""
        storage = LazyMemmapStorage(capacity, scratch_dir=rows_dir, existsok=True)
        storage.set(range(0, 1), template[:1], set_cursor=False)  # lays out the files
        storage._len = 0
        for key, (shape, dtype) in _row_spec(self._doc["meta"]).items():
            reserve_file(rows_dir / f"{_key_name(key)}.memmap", capacity * _row_bytes(shape, dtype))
        return storage

    def _ensure_capacity(self, needed: int, template: TensorDict) -> None:
        rows_dir = self.rows_dir
        cap = int(self._doc["capacity"])
        if len(self) == 0:
            cap = max(cap, needed)
            self._storage = None
            shutil.rmtree(rows_dir, ignore_errors=True)  # leftovers of an uncommitted first episode
            self._storage = self._lay_out(rows_dir, cap, template)
            self._doc["capacity"] = cap
            return
        if needed <= cap:
            return
        # copy the committed rows into a new directory, then commit it by rewriting store.json: a kill at any
        # moment leaves store.json naming a complete directory (readers that mapped the old one keep it)
        new_cap = max(2 * cap, needed)
        self._remove_stale_rows_dirs()
        new_dir = self.path / f"{ROWS_DIR}.{new_cap}"
        old = self.storage
        grown = self._lay_out(new_dir, new_cap, old.get(slice(0, 1)))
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
        self._commit(committed)
        shutil.rmtree(rows_dir, ignore_errors=True)
        self._storage = self._load_storage(new_dir, self._doc["meta"], new_cap, n)

    # -- adding -------------------------------------------------------------------------------------

    def task_index(self, language: str) -> int:
        """Index of the task with this instruction; a new task is added (its embedding computed) if needed."""
        for t in self._doc["tasks"]:
            if t["language_instruction"] == language:
                return int(t["task_index"])
        with self._writing():
            for t in self._doc["tasks"]:  # another writer may have added it meanwhile
                if t["language_instruction"] == language:
                    return int(t["task_index"])
            if self._encoder is None:
                self._encoder = make_language_encoder(self._doc["meta"]["language_encoder"])
            emb = self._encoder.encode([language]).float().reshape(1, -1)
            meta = self._doc["meta"]
            if meta["embedding_dim"] is None:
                meta["embedding_dim"] = int(emb.shape[1])
            table = torch.cat([self.language_table.reshape(-1, emb.shape[1]), emb], 0).contiguous()
            try:
                with atomic_path(self.path / LANGUAGE_FILE) as tmp:
                    save_file({"table": table}, str(tmp))
            except Exception as e:
                self._reload()
                raise StoreError(
                    f"clip store {self.path}: could not add task {language!r} ({describe_io_error(e)}); "
                    "the store is unchanged"
                ) from e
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
        ``source`` names where it came from (``has_source`` skips it on a rerun). Holds the writer lock and
        appends after whatever other writers committed; returns the episode id. A failed write (disk full,
        file-size limit) leaves the store as it was and raises one :class:`StoreError` (a growth committed
        before the failure stays: the same episodes in a bigger rows directory).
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
        with self._writing():
            eid = len(self._doc["episodes"])
            before = len(self.episode_ids())
            states_file = self.path / STATES_DIR / f"{eid}.npy"
            try:
                return self._append(rows, eid, language, bool(success), split, source, info, states_file)
            except BaseException as e:
                self._roll_back(eid, states_file)
                if isinstance(e, InputError) or not isinstance(e, Exception):
                    raise
                raise StoreError(
                    f"clip store {self.path}: appending episode {eid} failed ({describe_io_error(e)}); "
                    f"the store is unchanged ({before} episodes)"
                ) from e

    def _roll_back(self, eid: int, states_file: Path) -> None:
        """After a failed append of episode ``eid``: back to the committed state, without the files the
        append wrote and did not commit."""
        try:
            self._reload()
        except StoreError:
            return  # store.json itself is unreadable now: leave every file as it is
        if len(self._doc["episodes"]) > eid:
            return  # the append committed after all
        states_file.unlink(missing_ok=True)
        self._remove_stale_rows_dirs()

    def _append(
        self,
        rows: TensorDict,
        eid: int,
        language: str,
        success: bool,
        split: str | None,
        source: str | None,
        info: dict[str, Any],
        states_file: Path,
    ) -> int:
        task = self.task_index(language)
        out = self._normalise_rows(rows, eid, task, success)
        if split is None:
            n_val = sum(1 for e in self.episode_ids("val") if self._doc["episodes"][e]["task_index"] == task)
            split = "val" if n_val < self._doc["meta"]["val_episodes_per_task"] else "train"
        start, t_len = len(self), out.batch_size[0]
        sums = {_key_name(k): _crc(out.get(k)) for k in _row_spec(self._doc["meta"])}
        has_states = SIM_STATE in rows.keys(True)
        if has_states:  # (before a growth, which commits on its own)
            buf = io.BytesIO()
            np.save(buf, torch.as_tensor(rows.get(SIM_STATE)).numpy())
            states_file.parent.mkdir(exist_ok=True)
            with atomic_path(states_file) as tmp:
                tmp.write_bytes(buf.getbuffer())
        self._ensure_capacity(start + t_len, out)
        storage = self.storage if self._storage is None else self._storage
        storage.set(range(start, start + t_len), out, set_cursor=False)
        storage._len = start + t_len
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
            "crc32": sums,
        }
        if has_states:
            entry["states_crc32"] = _crc(buf.getbuffer())
        table = self.language_table
        for i, t in enumerate(self._doc["tasks"]):
            t.setdefault("crc32", _crc(table[i]))
        doc = copy.deepcopy(self._doc)
        doc["episodes"].append(entry)
        doc["num_rows"] = start + t_len
        self._commit(doc)  # commits the episode
        self._doc = doc
        self._committed_tasks = len(doc["tasks"])
        self._samplers.clear()
        self._verified.add(eid)
        with contextlib.suppress(OSError):
            self._write_storage_metadata(self.rows_dir, start + t_len)
        return eid

    def drop_episode(self, eid: int, reason: str = "damaged") -> None:
        """Take episode ``eid`` out of the store (sampling, ``episode_ids``, ``has_source``) without touching
        the other episodes' rows; its rows stay as unused space. Re-annotating its source adds it again."""
        with self._writing():
            entries = self._doc["episodes"]
            if not 0 <= int(eid) < len(entries):
                raise StoreError(f"episode {eid} not in store {self.path}")
            doc = copy.deepcopy(self._doc)
            doc["episodes"][int(eid)]["dropped"] = str(reason)
            self._commit(doc)
            self._doc = doc
            self._samplers.clear()

    # -- checking -----------------------------------------------------------------------------------

    def verify(self, progress: bool = False, episodes: Iterable[int] | None = None) -> VerifyReport:
        """Check every (not dropped) episode's rows, read straight from the files, and states against the
        checksums committed with them; works on a store whose rows files have the wrong size."""
        meta, cap = self._doc["meta"], int(self._doc["capacity"])
        report = VerifyReport()
        if len(self):
            report.files = _check_rows_files(self.rows_dir, meta, cap)
        ids = self.episode_ids() if episodes is None else [int(e) for e in episodes]
        spec = _row_spec(meta) if len(self) else {}
        fds: dict[str, int | None] = {}
        for key in spec:
            name = _key_name(key)
            try:
                fds[name] = os.open(self.rows_dir / f"{name}.memmap", os.O_RDONLY)
            except FileNotFoundError:
                fds[name] = None
        total = sum(self._doc["episodes"][e]["length"] for e in ids) * sum(
            _row_bytes(*s) for s in spec.values()
        )
        bar = tqdm(
            total=total, desc=f"verify {self.path.name}", unit="B", unit_scale=True, disable=not progress
        )
        try:
            for eid in ids:
                e = self._doc["episodes"][eid]
                sums = e.get("crc32")
                if not sums:
                    report.unchecked.append(eid)
                    continue
                bad = []
                for key, (shape, dtype) in spec.items():
                    name, size = _key_name(key), _row_bytes(shape, dtype)
                    want = e["length"] * size
                    fd = fds[name]
                    data = b"" if fd is None else os.pread(fd, want, e["start"] * size)
                    report.bytes += len(data)
                    bar.update(want)
                    file = self.rows_dir / f"{name}.memmap"
                    if len(data) < want:
                        bad.append(f"{file}: ends before rows {e['start']}..{e['start'] + e['length'] - 1}")
                    elif name in sums and (zlib.crc32(data) & 0xFFFFFFFF) != sums[name]:
                        bad.append(f"{file}: rows {e['start']}..{e['start'] + e['length'] - 1} changed")
                if e.get("has_states"):
                    problem = self._states_problem(e)[0]
                    if problem:
                        bad.append(problem)
                if bad:
                    report.damaged[eid] = bad
                else:
                    self._verified.add(eid)
                report.checked += 1
        finally:
            bar.close()
            for fd in fds.values():
                if fd is not None:
                    os.close(fd)
        return report

    def drop_damaged(self, report: VerifyReport) -> list[int]:
        """Drop the episodes ``report`` found damaged and give rows files of the wrong size their committed
        size back (the missing part belonged to dropped episodes or to unused capacity); returns the ids."""
        with self._writing():
            doc = copy.deepcopy(self._doc)
            for eid in report.damaged:
                doc["episodes"][eid]["dropped"] = "damaged: " + "; ".join(report.damaged[eid])[:500]
            meta, cap = doc["meta"], int(doc["capacity"])
            if len(self):
                for key, (shape, dtype) in _row_spec(meta).items():
                    file = self.rows_dir / f"{_key_name(key)}.memmap"
                    size = cap * _row_bytes(shape, dtype)
                    if not file.exists() or file.stat().st_size != size:
                        file.parent.mkdir(parents=True, exist_ok=True)
                        with open(file, "ab") as f:
                            f.truncate(size)
            self._commit(doc)
            self._doc = doc
            self._storage = None
            self._samplers.clear()
        return sorted(report.damaged)

    def record_checksums(self) -> list[int]:
        """Record the checksums of the episodes (rows, states) and tasks that have none: those of a store
        written before checksums existed. What is recorded is what the files hold now. Returns the ids."""
        with self._writing():
            doc = copy.deepcopy(self._doc)
            todo = [e for e in doc["episodes"] if not e.get("crc32") and not e.get("dropped")]
            if not todo and all("crc32" in t for t in doc["tasks"]):
                return []
            data = self.storage._storage if len(self) else None
            for e in todo:
                a, b = e["start"], e["start"] + e["length"]
                e["crc32"] = {
                    _key_name(k): _crc(data.get(k)[a:b].as_subclass(torch.Tensor))
                    for k in _row_spec(doc["meta"])
                }
                file = self.path / STATES_DIR / f"{e['episode']}.npy"
                if e.get("has_states", file.exists()) and file.exists():
                    e["has_states"] = True
                    e["states_crc32"] = _crc(file.read_bytes())
            table = self.language_table
            for i, t in enumerate(doc["tasks"]):
                t.setdefault("crc32", _crc(table[i]))
            self._commit(doc)
            self._doc = doc
        return [e["episode"] for e in todo]

    def _verify_read(self, eids: Iterable[int]) -> None:
        """Check the episodes ``eids`` not checked yet by this object; raise StoreDamagedError if damaged."""
        todo = sorted({int(e) for e in eids} - self._verified)
        if not todo:
            return
        data = self.storage._storage
        damaged = {}
        for eid in todo:
            e = self._doc["episodes"][eid]
            a, b = e["start"], e["start"] + e["length"]
            cols = {k: data.get(k)[a:b].as_subclass(torch.Tensor) for k in _row_spec(self._doc["meta"])}
            bad = self._mismatches(e, cols)
            if bad:
                damaged[eid] = bad
            else:
                self._verified.add(eid)
        if damaged:
            raise self._damaged(damaged)

    # -- sampling -----------------------------------------------------------------------------------

    def sampler(
        self, split: str | None = "train", episodes: Sequence[int] | None = None
    ) -> PaddedClipSampler:
        """The clip sampler of ``split`` (over its episodes' frames, as store.json commits them; over those of
        ``episodes`` only, a subset of the split's, when given)."""
        subset = None if episodes is None else tuple(sorted({int(e) for e in episodes}))
        if (split, subset) not in self._samplers:
            episodes = self.episode_ids(split)
            if subset is not None:
                outside = sorted(set(subset) - set(episodes))
                if outside or not subset:
                    raise StoreError(
                        f"store {self.path}: episodes {list(subset)} to sample are not all {split!r} episodes"
                        f" (not: {outside})"
                    )
                episodes = list(subset)
            if split is not None and not episodes:
                raise StoreError(f"store {self.path} has no {split!r} episodes")
            entries = [self._doc["episodes"][e] for e in episodes]
            first = torch.tensor([e["start"] for e in entries], dtype=torch.long)
            last = torch.tensor([e["start"] + e["length"] - 1 for e in entries], dtype=torch.long)
            self._samplers[(split, subset)] = PaddedClipSampler(
                history=self.history, future=self.future, episodes=episodes, bounds=(first, last)
            )
        return self._samplers[(split, subset)]

    def sample(
        self,
        batch_size: int,
        split: str | None = "train",
        generator: torch.Generator | None = None,
        verify: bool | None = None,
        episodes: Sequence[int] | None = None,
    ) -> TensorDict:
        """``batch_size`` model samples (layout of flip_rl/data/schema.py), current frames drawn uniformly over
        the split's frames (those of ``episodes``, a subset of the split's, when given). Besides the schema keys: ``episode``/``step`` of frame t and ``("history","valid")``
        (B×h, False where the history is padding before the first frame). ``verify`` (default: the store's)
        checks each episode the batch reads against its checksums, once per episode and store object."""
        storage = self.storage
        sampler = self.sampler(split, episodes)
        current, start, stop = sampler.sample_current(storage, int(batch_size), generator)
        if (self.verify_reads if verify is None else verify) and not self._verified.issuperset(
            sampler.episodes
        ):
            first = sampler.bounds[0]
            ids = torch.tensor(sampler.episodes, dtype=torch.long)
            self._verify_read(ids[torch.searchsorted(first, start.unique())].tolist())
        h, f, ta = self.history, self.future, self.action_horizon
        rows = clip_rows(current, start, stop, clip_offsets(h, f))  # B×(h+F)
        data = storage._storage
        b = current.shape[0]
        pixels = _take(data.get(PIXELS), rows)  # B×(h+F)×V×3×H×W
        act_rows = clip_rows(current, start, stop, torch.arange(ta))
        in_episode = (current[:, None] + torch.arange(ta)[None]) <= stop[:, None]
        task = _take(data.get(TASK_INDEX), current)
        if bool(((task < 0) | (task >= len(self._doc["tasks"]))).any()):
            raise StoreError(
                f"clip store {self.path} is damaged: {self.rows_dir / 'task_index'}.memmap holds task indices "
                f"outside 0..{len(self._doc['tasks']) - 1}; `flip-rl verify {self.path}` lists the episodes"
            )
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
        ``clips × (history + future)`` raw rows (reshape to ``[clips, history + future]``); ``clips_per_batch``
        defaults to 32. ``rb.extend`` raises: append with :meth:`add_episode`."""
        clips = DEFAULT_CLIPS_PER_BATCH if clips_per_batch is None else int(clips_per_batch)
        return TensorDictReplayBuffer(
            storage=self.storage,
            sampler=self.sampler(split),
            writer=_StoreWriter(self.path),
            batch_size=clips * (self.history + self.future),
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
    of whole, edge-padded clips, clip-major (``clips_per_batch``, default 32). For model samples use
    :meth:`ClipStore.sample`; to append, :meth:`ClipStore.add_episode` (``rb.extend`` raises)."""
    return ClipStore.open(path, history=history, future=future).buffer(split, clips_per_batch)


def cli_verify(args: argparse.Namespace) -> int:
    """``flip-rl verify STORE [--drop] [--record-missing]``: check every episode against its checksums (exit 1
    if any is damaged or a rows file has the wrong size; ``--drop`` then drops the damaged episodes;
    ``--record-missing`` records checksums for episodes written before checksums existed)."""
    store = ClipStore.open(args.store, check=False)
    report = store.verify(progress=not args.quiet)
    for problem in report.files:
        print(f"verify: damaged file: {problem}")
    for eid, problems in sorted(report.damaged.items()):
        e = store.episodes[eid]
        print(f"verify: episode {eid} damaged (source {e.get('source')}): " + "; ".join(problems))
    n = len(store.episode_ids())
    if report.unchecked and args.record_missing:
        recorded = store.record_checksums()
        print(
            f"verify: recorded the checksums of {len(recorded)} episodes that had none (as their files are now)"
        )
    elif report.unchecked:
        print(
            f"verify: {len(report.unchecked)} episodes have no checksums (added before checksums existed; "
            "--record-missing records them as their files are now)"
        )
    if report.ok:
        print(f"verify: {store.path}: {report.checked} episodes checked, {report.bytes} bytes, no damage")
        return 0
    ids = sorted(report.damaged)
    print(f"verify: {store.path}: damaged episodes {ids} of {n}" + ("" if ids else " (none; files only)"))
    if args.drop:
        store.drop_damaged(report)
        print(
            f"verify: dropped {ids}; the store now has {len(store.episode_ids())} episodes "
            "(annotating their sources again adds them back)"
        )
    else:
        print(f"verify: `flip-rl verify {store.path} --drop` drops them, leaving the others as they are")
    return 1


__all__ = [
    "ClipStore",
    "StoreDamagedError",
    "StoreError",
    "VerifyReport",
    "make_clip_buffer",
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
