"""LIBERO's released-demonstration HDF5 layout, both ways: write, validate, load (with re-rendering), import.

Layout (as in LIBERO's released files, so tools made for them read ours)::

    data                      attrs: problem_info (JSON, has language_instruction), env_args (JSON),
                                     bddl_file_name, macros_image_convention, num_demos, total
    data/demo_<i>/            attrs: num_samples, model_file (MJCF XML), init_state (S,)
        actions               T×7     float64
        executed_actions      T×7     float64   (noise-injected demos only) what the env executed
        states                T×S     float64   flattened MuJoCo state [time, qpos, qvel] before the action
        robot_states          T×9     float64   gripper qpos, eef pos, eef quat
        rewards, dones        T       uint8     1 at the last (successful) step
        obs/agentview_rgb     T×H×W×3 uint8     as rendered: upside down under the "opengl" convention
        obs/eye_in_hand_rgb   T×H×W×3 uint8
        obs/gripper_states    T×2, obs/joint_states T×7, obs/ee_states T×6, obs/ee_pos T×3, obs/ee_ori T×3

Loading yields ``(meta, rows)`` with ``rows`` a TensorDict[T] of schema rows (flip_rl/data/schema.py):
upright ``("obs","pixels")`` V×3×H×W, ``("obs","proprio")`` 15, ``("obs","sim_state")``, ``"action"``,
``"step"``, ``"success"``, ``("next","done")`` and ``"language_instruction"``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from flip_rl.data.schema import (
    ACTION,
    DONE,
    EXPERT_EXECUTED_ACTION,
    LANGUAGE,
    PIXELS,
    PROPRIO,
    SIM_STATE,
    STEP,
    SUCCESS,
)
from flip_rl.envs.libero_tasks import find_task_by_bddl
from flip_rl.envs.observations import PROPRIO_DIM, lowdim_from_proprio, proprio_from_lowdim
from flip_rl.envs.replay import StateRenderer
from flip_rl.errors import InputError
from flip_rl.io import atomic_path

# camera view name (robosuite) <-> obs dataset name (LIBERO files)
_VIEW_TO_KEY = {"agentview": "agentview_rgb", "robot0_eye_in_hand": "eye_in_hand_rgb"}
_KEY_TO_VIEW = {v: k for k, v in _VIEW_TO_KEY.items()}
OBJECT_STATE_KEY = "object"  # obs/ dataset of the object-state columns of proprio (env.object_state)
_LOWDIM = {"gripper_states": 2, "joint_states": 7, "ee_states": 6, "ee_pos": 3, "ee_ori": 3}
_REQUIRED_ATTRS = ("problem_info", "env_args", "bddl_file_name")
_DEMO_RE = re.compile(r"^demo_(\d+)$")


class HDF5FormatError(InputError):
    """A LIBERO HDF5 file that does not have the expected layout; names the file, episode and key."""

    def __init__(
        self, file: str | os.PathLike, message: str, *, demo: str | None = None, key: str | None = None
    ):
        self.file, self.demo, self.key = str(file), demo, key
        where = "".join([f" episode {demo}" if demo else "", f" key {key!r}" if key else ""])
        super().__init__(f"{self.file}:{where}: {message}" if where else f"{self.file}: {message}")


def obs_key(view: str) -> str:
    """``"agentview"`` → ``"agentview_rgb"``, ``"robot0_eye_in_hand"`` → ``"eye_in_hand_rgb"``."""
    return _VIEW_TO_KEY.get(view, f"{view}_rgb")


def view_name(key: str) -> str:
    """Inverse of :func:`obs_key`."""
    return _KEY_TO_VIEW.get(key, key[: -len("_rgb")] if key.endswith("_rgb") else key)


def _ordered_views(views: Sequence[str]) -> list[str]:
    known = [v for v in _VIEW_TO_KEY if v in views]
    return known + sorted(v for v in views if v not in _VIEW_TO_KEY)


def demo_names(data: h5py.Group) -> list[str]:
    """``demo_<i>`` groups of ``data`` sorted by ``i``."""
    names = [k for k in data.keys() if _DEMO_RE.match(k)]
    return sorted(names, key=lambda k: int(_DEMO_RE.match(k).group(1)))


def _json_attr(value: Any) -> dict:
    if isinstance(value, bytes):
        value = value.decode()
    return json.loads(value) if isinstance(value, str) else dict(value)


def _str_attr(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------


def libero_header(
    *,
    bddl_file: str,
    language: str,
    problem_name: str,
    image_size: int,
    views: Sequence[str],
    domain_name: str = "robosuite",
    env_name: str | None = None,
    image_convention: str = "opengl",
    extra_env_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``data`` group attrs of a LIBERO file (what :func:`write_libero_hdf5` takes as ``header``)."""
    env_kwargs = {
        "bddl_file_name": bddl_file,
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "camera_names": list(views),
        "camera_heights": int(image_size),
        "camera_widths": int(image_size),
        "camera_depths": False,
        "control_freq": 20,
        "has_renderer": False,
        "has_offscreen_renderer": True,
        "use_camera_obs": True,
        **dict(extra_env_kwargs or {}),
    }
    env_args = {
        "type": 1,
        "env_name": env_name or problem_name,
        "problem_name": problem_name,
        "bddl_file": bddl_file,
        "env_kwargs": env_kwargs,
    }
    content = Path(bddl_file).read_text() if os.path.isfile(bddl_file) else ""
    return {
        "env_name": env_name or problem_name,
        "problem_info": json.dumps(
            {"problem_name": problem_name, "domain_name": domain_name, "language_instruction": language}
        ),
        "env_args": json.dumps(env_args),
        "bddl_file_name": bddl_file,
        "bddl_file_content": content,
        "macros_image_convention": image_convention,
    }


def episode_from_rows(
    rows: TensorDict,
    *,
    views: Sequence[str],
    image_convention: str = "opengl",
    model_file: str = "",
    success: bool | None = None,
    attrs: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Schema rows (TensorDict[T], upright pixels V×3×H×W) → one LIBERO ``demo_<i>`` (dict for the writer).

    ``success`` (default: any ``"success"`` row) sets ``rewards[-1]``; ``dones[-1]`` is always 1.
    """
    t = rows.batch_size[0]
    pixels = rows.get(PIXELS).numpy()
    if pixels.shape[1] != len(views):
        raise InputError(f"rows have {pixels.shape[1]} views, but views={list(views)}")
    frames = np.ascontiguousarray(pixels.transpose(0, 1, 3, 4, 2))  # T×V×H×W×3, upright
    if image_convention == "opengl":
        frames = np.ascontiguousarray(frames[:, :, ::-1])
    proprio = rows.get(PROPRIO).numpy()
    lowdim = lowdim_from_proprio(proprio[:, :PROPRIO_DIM])
    if success is None:
        success = bool(rows.get(SUCCESS).any()) if SUCCESS in rows.keys() else False
    rewards = np.zeros(t, dtype=np.uint8)
    dones = np.zeros(t, dtype=np.uint8)
    dones[-1] = 1
    rewards[-1] = 1 if success else 0
    states = rows.get(SIM_STATE).numpy().astype(np.float64)
    obs = {obs_key(v): frames[:, i] for i, v in enumerate(views)}
    obs.update({k: lowdim[k] for k in _LOWDIM})
    if proprio.shape[1] > PROPRIO_DIM:  # env.object_state: the privileged object state, robomimic's name
        obs[OBJECT_STATE_KEY] = proprio[:, PROPRIO_DIM:].astype(np.float64)
    episode = {
        "actions": rows.get(ACTION).numpy().astype(np.float64),
        "states": states,
        "robot_states": lowdim["robot_states"],
        "rewards": rewards,
        "dones": dones,
        "obs": obs,
        "attrs": {"num_samples": t, "model_file": model_file, "init_state": states[0], **dict(attrs or {})},
    }
    if EXPERT_EXECUTED_ACTION in rows.keys():  # noise-injected demos: what the env executed
        episode["executed_actions"] = rows.get(EXPERT_EXECUTED_ACTION).numpy().astype(np.float64)
    return episode


def _write_demo(data: h5py.Group, name: str, episode: Mapping[str, Any]) -> int:
    grp = data.create_group(name)
    for key in ("actions", "states", "robot_states", "rewards", "dones"):
        grp.create_dataset(key, data=np.asarray(episode[key]))
    if "executed_actions" in episode:
        grp.create_dataset("executed_actions", data=np.asarray(episode["executed_actions"]))
    obs = grp.create_group("obs")
    for key, value in episode["obs"].items():
        value = np.asarray(value)
        if value.dtype == np.uint8 and value.ndim == 4:
            obs.create_dataset(
                key, data=value, chunks=(1, *value.shape[1:]), compression="gzip", compression_opts=4
            )
        else:
            obs.create_dataset(key, data=value)
    for key, value in episode.get("attrs", {}).items():
        grp.attrs[key] = value
    return int(np.asarray(episode["actions"]).shape[0])


def _write_header(data: h5py.Group, header: Mapping[str, Any]) -> None:
    for key, value in header.items():
        data.attrs[key] = value


def write_libero_hdf5(
    path: str | os.PathLike, episodes: Sequence[Mapping[str, Any]], header: Mapping[str, Any]
) -> Path:
    """Write a complete LIBERO file atomically (temp file, then rename): ``demo_0 .. demo_{n-1}``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            _write_header(data, header)
            total = sum(_write_demo(data, f"demo_{i}", ep) for i, ep in enumerate(episodes))
            data.attrs["num_demos"] = len(episodes)
            data.attrs["total"] = total
    return path


def append_libero_hdf5(
    path: str | os.PathLike, episodes: Sequence[Mapping[str, Any]], header: Mapping[str, Any]
) -> Path:
    """Add episodes to a LIBERO file (creating it if missing), atomically: the old file stays intact
    until the complete new one replaces it. New demos are numbered after the existing ones."""
    path = Path(path)
    if not path.exists():
        return write_libero_hdf5(path, episodes, header)
    validate_libero_hdf5(path)
    with atomic_path(path) as tmp:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "a") as f:
            data = f["data"]
            names = demo_names(data)
            start = int(_DEMO_RE.match(names[-1]).group(1)) + 1 if names else 0
            added = sum(_write_demo(data, f"demo_{start + i}", ep) for i, ep in enumerate(episodes))
            data.attrs["num_demos"] = len(names) + len(episodes)
            data.attrs["total"] = int(data.attrs.get("total", 0)) + added
    return path


# ------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------


@dataclass
class FileSummary:
    """What :func:`validate_libero_hdf5` found in a valid file."""

    path: str
    language_instruction: str
    bddl_file_name: str
    env_args: dict
    problem_info: dict
    image_convention: str
    views: list[str]
    image_size: int
    demos: list[str] = field(default_factory=list)
    num_samples: list[int] = field(default_factory=list)
    state_dim: int = 0


def _open(path: Path) -> h5py.File:
    if not path.is_file():
        raise HDF5FormatError(path, "no such file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise HDF5FormatError(path, f"not a readable HDF5 file (truncated or corrupt): {e}") from None


def _check_dataset(
    path: Path,
    grp: h5py.Group,
    demo: str,
    key: str,
    length: int | None,
    tail: tuple | None,
    dtype: Any = None,
) -> h5py.Dataset:
    if key not in grp:
        raise HDF5FormatError(path, "missing dataset", demo=demo, key=key)
    ds = grp[key]
    if not isinstance(ds, h5py.Dataset):
        raise HDF5FormatError(path, "expected a dataset, found a group", demo=demo, key=key)
    shape = ds.shape
    if length is not None and (len(shape) == 0 or shape[0] != length):
        raise HDF5FormatError(path, f"shape {shape}: expected {length} steps", demo=demo, key=key)
    if tail is not None:
        ok = len(shape) == 1 + len(tail) and all(
            t is None or s == t for s, t in zip(shape[1:], tail, strict=True)
        )
        if not ok:
            want = "×".join(
                "T" if i == 0 else ("*" if t is None else str(t)) for i, t in enumerate((0, *tail))
            )
            raise HDF5FormatError(path, f"shape {shape}: expected {want}", demo=demo, key=key)
    if dtype is not None and ds.dtype != dtype:
        raise HDF5FormatError(path, f"dtype {ds.dtype}: expected {np.dtype(dtype)}", demo=demo, key=key)
    if dtype is None and ds.dtype.kind not in "biuf":
        raise HDF5FormatError(path, f"dtype {ds.dtype}: expected numbers", demo=demo, key=key)
    if shape and shape[0] > 0:
        try:
            ds[-1]  # the tail is what a truncated file loses
        except (OSError, RuntimeError) as e:
            raise HDF5FormatError(
                path, f"unreadable data (truncated file?): {e}", demo=demo, key=key
            ) from None
    return ds


def validate_libero_hdf5(path: str | os.PathLike) -> FileSummary:
    """Check a LIBERO HDF5 file's layout; raise :class:`HDF5FormatError` naming file, episode and key."""
    path = Path(path)
    with _open(path) as f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise HDF5FormatError(path, "missing group", key="data")
        data = f["data"]
        for key in _REQUIRED_ATTRS:
            if key not in data.attrs:
                raise HDF5FormatError(path, "missing attribute of group data", key=key)
        try:
            problem_info = _json_attr(data.attrs["problem_info"])
            env_args = _json_attr(data.attrs["env_args"])
        except (ValueError, TypeError) as e:
            raise HDF5FormatError(path, f"attribute is not JSON: {e}", key="problem_info/env_args") from None
        if "language_instruction" not in problem_info:
            raise HDF5FormatError(path, "problem_info has no language_instruction", key="problem_info")
        convention = _str_attr(data.attrs.get("macros_image_convention", "opengl"))
        if convention not in ("opengl", "opencv"):
            raise HDF5FormatError(
                path, f"unknown image convention {convention!r}", key="macros_image_convention"
            )
        names = demo_names(data)
        if not names:
            raise HDF5FormatError(path, "no demo_<i> episodes in group data", key="data")
        summary = FileSummary(
            path=str(path),
            language_instruction=str(problem_info["language_instruction"]),
            bddl_file_name=_str_attr(data.attrs["bddl_file_name"]),
            env_args=env_args,
            problem_info=problem_info,
            image_convention=convention,
            views=[],
            image_size=0,
        )
        for demo in names:
            grp = data[demo]
            if "actions" not in grp:
                raise HDF5FormatError(path, "missing dataset", demo=demo, key="actions")
            t = grp["actions"].shape[0] if grp["actions"].ndim >= 1 else 0
            if t == 0:
                raise HDF5FormatError(path, "empty episode", demo=demo, key="actions")
            _check_dataset(path, grp, demo, "actions", t, (7,))
            states = _check_dataset(path, grp, demo, "states", t, (None,))
            if summary.state_dim and states.shape[1] != summary.state_dim:
                raise HDF5FormatError(
                    path,
                    f"state size {states.shape[1]} differs from earlier episodes ({summary.state_dim})",
                    demo=demo,
                    key="states",
                )
            summary.state_dim = states.shape[1]
            _check_dataset(path, grp, demo, "robot_states", t, (None,))
            for key in ("rewards", "dones"):
                _check_dataset(path, grp, demo, key, t, None)
            if "obs" not in grp:
                raise HDF5FormatError(path, "missing group", demo=demo, key="obs")
            obs = grp["obs"]
            for key, n in _LOWDIM.items():
                _check_dataset(path, obs, demo, f"{key}", t, (n,))
            rgb = sorted(k for k in obs.keys() if k.endswith("_rgb"))
            if not rgb:
                raise HDF5FormatError(
                    path, "no camera images (obs/*_rgb)", demo=demo, key="obs/agentview_rgb"
                )
            views = _ordered_views([view_name(k) for k in rgb])
            if summary.views and views != summary.views:
                raise HDF5FormatError(
                    path, f"views {views} differ from earlier episodes {summary.views}", demo=demo, key="obs"
                )
            summary.views = views
            for view in views:
                ds = _check_dataset(path, obs, demo, obs_key(view), t, (None, None, 3), np.uint8)
                size = ds.shape[1]
                if ds.shape[2] != size:
                    raise HDF5FormatError(
                        path, f"non-square images {ds.shape[1:3]}", demo=demo, key=obs_key(view)
                    )
                if summary.image_size and size != summary.image_size:
                    raise HDF5FormatError(
                        path, f"image size {size} differs from earlier episodes", demo=demo, key=obs_key(view)
                    )
                summary.image_size = size
            num = grp.attrs.get("num_samples", t)
            if int(num) != t:
                raise HDF5FormatError(
                    path, f"num_samples {int(num)} but {t} actions", demo=demo, key="num_samples"
                )
            summary.demos.append(demo)
            summary.num_samples.append(t)
    return summary


# ------------------------------------------------------------------------------------------------
# loading
# ------------------------------------------------------------------------------------------------


def _task_of(bddl_file_name: str) -> dict[str, Any]:
    try:
        task = find_task_by_bddl(bddl_file_name)
    except Exception:  # noqa: BLE001 - unknown task: leave suite/task out of meta
        task = None
    if task is None:
        return {"suite": None, "task_id": None, "task_name": Path(bddl_file_name).stem}
    return {"suite": task.suite, "task_id": task.task_id, "task_name": task.name}


def _read(path: Path, ds: h5py.Dataset, demo: str, key: str) -> np.ndarray:
    try:
        return ds[()]
    except (OSError, RuntimeError) as e:
        raise HDF5FormatError(path, f"unreadable data (truncated file?): {e}", demo=demo, key=key) from None


def load_episodes(
    path: str | os.PathLike,
    *,
    image_size: int | None = None,
    views: Sequence[str] | None = None,
    max_episodes: int | None = None,
    renderers: dict | None = None,
) -> Iterator[tuple[dict[str, Any], TensorDict]]:
    """Yield ``(meta, rows)`` per episode of a LIBERO HDF5 file (validated first).

    ``rows`` is a TensorDict[T] of schema rows (module docstring). With ``image_size``/``views`` other than
    the file's, frames are re-rendered by replaying ``states`` through a :class:`StateRenderer`
    (``renderers``: an optional dict cache of renderers keyed by (BDDL file name, views), shared across
    calls). ``meta`` has ``file``,
    ``demo``, ``demo_index``, ``language_instruction``, ``bddl_file_name``, ``env_args``, ``problem_info``,
    ``suite``, ``task_id``, ``task_name``, ``num_samples``, ``image_size``, ``views``, ``success``,
    ``rerendered`` and the demo's own attrs (except ``model_file``).
    """
    path = Path(path)
    summary = validate_libero_hdf5(path)
    want_size = summary.image_size if image_size is None else int(image_size)
    want_views = list(summary.views) if views is None else list(views)
    if not want_views:
        raise InputError(f"views must name at least one camera, got {views!r}")
    rerender = want_size != summary.image_size or any(v not in summary.views for v in want_views)
    renderer = None
    if rerender:
        cache = renderers if renderers is not None else {}
        ckey = (Path(summary.bddl_file_name).name, tuple(want_views))
        if ckey not in cache:
            cache[ckey] = StateRenderer.from_env_args(
                summary.bddl_file_name, summary.env_args, image_size=want_size, views=want_views
            )
        renderer = cache[ckey]
        renderer.set_image_size(want_size)  # one renderer (scene + GL context) serves every size
    task = _task_of(summary.bddl_file_name)
    language = summary.language_instruction
    demos = summary.demos if max_episodes is None else summary.demos[: int(max_episodes)]
    with h5py.File(path, "r") as f:
        data = f["data"]
        for index, demo in enumerate(demos):
            grp = data[demo]
            t = grp["actions"].shape[0]
            states = _read(path, grp["states"], demo, "states").astype(np.float64)
            if renderer is not None:
                if states.shape[1] != renderer.state_dim:
                    raise HDF5FormatError(
                        path,
                        f"state size {states.shape[1]} does not match the scene ({renderer.state_dim})",
                        demo=demo,
                        key="states",
                    )
                model_file = _str_attr(grp.attrs.get("model_file", ""))
                if model_file:  # the demo's own placement of the jointless bodies (not in its states)
                    renderer.set_fixture_poses_from_xml(model_file)
                frames = renderer.render_rgb(states)  # T×V×H×W×3 upright
            else:
                frames = np.stack(
                    [_read(path, grp["obs"][obs_key(v)], demo, f"obs/{obs_key(v)}") for v in want_views],
                    axis=1,
                )
                if summary.image_convention == "opengl":
                    frames = frames[:, :, ::-1]
            pixels = torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 1, 4, 2, 3)))
            lowdim = {k: _read(path, grp["obs"][k], demo, f"obs/{k}") for k in _LOWDIM}
            proprio = proprio_from_lowdim(lowdim)
            if OBJECT_STATE_KEY in grp["obs"]:
                extra = _read(path, grp["obs"][OBJECT_STATE_KEY], demo, f"obs/{OBJECT_STATE_KEY}")
                proprio = np.concatenate([proprio, np.asarray(extra, dtype=np.float32).reshape(t, -1)], 1)
            proprio = torch.from_numpy(proprio)
            rewards = _read(path, grp["rewards"], demo, "rewards").reshape(t)
            dones = _read(path, grp["dones"], demo, "dones").reshape(t).astype(bool)
            dones[-1] = True
            success = torch.from_numpy(rewards > 0)
            rows = TensorDict(
                {
                    PIXELS: pixels,
                    PROPRIO: proprio,
                    SIM_STATE: torch.from_numpy(states),
                    ACTION: torch.from_numpy(_read(path, grp["actions"], demo, "actions").astype(np.float32)),
                    STEP: torch.arange(t, dtype=torch.int64),
                    SUCCESS: success,
                    DONE: torch.from_numpy(dones),
                },
                batch_size=[t],
            )
            rows.set_non_tensor(LANGUAGE, language)
            attrs = {k: _attr_value(v) for k, v in grp.attrs.items() if k != "model_file"}
            meta = {
                **attrs,
                "file": str(path),
                "demo": demo,
                "demo_index": index,
                "language_instruction": language,
                "bddl_file_name": summary.bddl_file_name,
                "env_args": summary.env_args,
                "problem_info": summary.problem_info,
                **task,
                "num_samples": t,
                "image_size": want_size,
                "views": list(want_views),
                "success": bool(success.any()),
                "rerendered": renderer is not None,
                "proprio_dim": int(proprio.shape[-1]),
            }
            yield meta, rows


def _attr_value(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_model_file(path: str | os.PathLike, demo: str) -> str:
    """The MJCF XML stored in a demo's ``model_file`` attr ("" if absent)."""
    with _open(Path(path)) as f:
        return _str_attr(f["data"][demo].attrs.get("model_file", ""))


# ------------------------------------------------------------------------------------------------
# flip-rl import
# ------------------------------------------------------------------------------------------------


def _expand(paths: Sequence[str]) -> list[Path]:
    """Files as given; folders searched recursively, except ``failures/`` subfolders (collect's failed
    episodes, which are imported only when named explicitly)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.hdf5")) + sorted(p.rglob("*.h5"))
            out.extend(f for f in found if "failures" not in f.relative_to(p).parts[:-1])
        else:
            out.append(p)
    return out


def import_file(
    src: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    image_size: int | None = None,
    views: Sequence[str] | None = None,
    max_episodes: int | None = None,
    renderers: dict | None = None,
    progress: Any = None,
) -> tuple[Path, FileSummary, int, bool]:
    """Validate ``src``, re-render if asked, write it (LIBERO layout, opengl) to ``out_dir/<name>``.

    Returns (written path, source summary, episodes written, re-rendered?).
    """
    src = Path(src)
    summary = validate_libero_hdf5(src)
    dst = Path(out_dir) / src.name
    if dst.resolve() == src.resolve():
        raise InputError(f"--out {out_dir} would overwrite the input {src}")
    size = summary.image_size if image_size is None else int(image_size)
    view_list = list(summary.views) if views is None else list(views)
    header = {
        "env_name": summary.env_args.get("env_name", ""),
        "problem_info": json.dumps(summary.problem_info),
        "bddl_file_name": summary.bddl_file_name,
        "macros_image_convention": "opengl",
    }
    env_args = json.loads(json.dumps(summary.env_args))
    env_args.setdefault("env_kwargs", {})
    env_args["env_kwargs"].update(camera_names=view_list, camera_heights=size, camera_widths=size)
    header["env_args"] = json.dumps(env_args)
    with h5py.File(src, "r") as f:
        for key in ("bddl_file_content",):
            if key in f["data"].attrs:
                header[key] = f["data"].attrs[key]
    episodes = []
    rerendered = False
    for meta, rows in load_episodes(
        src, image_size=size, views=view_list, max_episodes=max_episodes, renderers=renderers
    ):
        rerendered = meta["rerendered"]
        extra = {k: v for k, v in meta.items() if k in ("init_state_id", "expert", "failure", "success_held")}
        episodes.append(
            episode_from_rows(
                rows,
                views=view_list,
                model_file=read_model_file(src, meta["demo"]),
                success=meta["success"],
                attrs=extra,
            )
        )
        if progress is not None:
            progress.update(1)
    write_libero_hdf5(dst, episodes, header)
    return dst, summary, len(episodes), rerendered


def cli_import(args: argparse.Namespace) -> int:
    """``flip-rl import PATH... --out DIR [--image-size N] [--views ...] [--max-episodes N]``."""
    files = _expand(args.paths)
    if not files:
        raise InputError(f"no HDF5 files found in {args.paths}")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries: dict[Path, FileSummary] = {}
    failed = 0
    for p in files:
        try:
            summaries[p] = validate_libero_hdf5(p)
        except InputError as e:
            failed += 1
            print(f"error: {e}")
    total = sum(
        len(s.demos) if args.max_episodes is None else min(len(s.demos), args.max_episodes)
        for s in summaries.values()
    )
    renderers: dict = {}
    with tqdm(total=total, desc="import", unit="episode") as bar:
        for p, _ in summaries.items():
            try:
                dst, s, n, rr = import_file(
                    p,
                    out_dir,
                    image_size=args.image_size,
                    views=args.views,
                    max_episodes=args.max_episodes,
                    renderers=renderers,
                    progress=bar,
                )
            except InputError as e:
                failed += 1
                bar.write(f"error: {e}")
                continue
            size = args.image_size or s.image_size
            views = args.views or s.views
            bar.write(
                f"{p} -> {dst}: {n} episodes, {sum(s.num_samples[:n])} steps, {size} px, views {','.join(views)}"
                f"{' (re-rendered from states)' if rr else ''}"
            )
    for r in renderers.values():
        r.close()
    ok = len(files) - failed
    print(f"imported {ok}/{len(files)} files into {out_dir}")
    return 0 if failed == 0 else 1
