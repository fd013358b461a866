"""Checkpoints: safetensors weights + torch (weights_only) optimizer state + JSON config, written atomically.

Layout of a checkpoint directory::

    ckpt/
      latest                  name of the newest complete checkpoint (written last, atomically)
      step_00001000/
        weights.safetensors   every module's state, keys "<module>.<param>"
        optim.pt              optimizer/scheduler states (loadable with torch.load(weights_only=True))
        meta.json             {"step", "config", "modules", "extra"}

A checkpoint directory only appears under its final name once complete, so a kill mid-write leaves the
previous one as ``latest``; so does a write that fails (disk full, ``ulimit -f``), with one
:class:`CheckpointError`. Nothing is ever unpickled: safetensors for tensors, JSON for the rest. The weights
file carries a crc32 of its tensors in its header (``optim.pt``'s is in meta.json): a truncated or edited file
is one :class:`CheckpointError` naming it, and so are weights that do not fit the config in meta.json.

A load checked against a config record compares what defines the network only: the record as seen through
``net_view`` (by default :func:`flip_rl.config.net_record`: each module section cut to its ``net`` fields),
so a changed evaluation, loss or training setting never blocks a load.
"""

from __future__ import annotations

import json
import shutil
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from flip_rl.config import net_record
from flip_rl.errors import InputError
from flip_rl.io import atomic_dir, describe_io_error, write_text_atomic

WEIGHTS = "weights.safetensors"
OPTIM = "optim.pt"
CRC_KEY = "flip_rl.crc32"  # safetensors header metadata: crc32 of the tensors' bytes, in key order

# The part of a config record that defines the network (flip_rl.config.net_record): what a load compares.
RecordView = Callable[[Mapping[str, Any]], Mapping[str, Any]]


class CheckpointError(InputError):
    """A checkpoint is missing, corrupted, or was written for another configuration."""


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def tensors_crc(tensors: Mapping[str, torch.Tensor]) -> int:
    """crc32 over the bytes of ``tensors`` in sorted key order (what a weights file's header records)."""
    crc = 0
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        crc = zlib.crc32(t.reshape(-1).view(torch.uint8).numpy() if t.numel() else b"", crc)
    return crc & 0xFFFFFFFF


def module_tensors(module: nn.Module, prefix: str = "") -> dict[str, torch.Tensor]:
    """CPU copies of ``module``'s state, keys ``"<prefix><param>"`` (what a weights file holds)."""
    return {f"{prefix}{k}": v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}


def write_weights(path: str | Path, tensors: Mapping[str, torch.Tensor]) -> None:
    """Write ``tensors`` as a safetensors file whose header records their crc32 (see :func:`read_weights`)."""
    save_file(dict(tensors), str(path), metadata={CRC_KEY: str(tensors_crc(tensors))})


def _file_crc(path: Path) -> int:
    return zlib.crc32(path.read_bytes()) & 0xFFFFFFFF


def read_weights(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The tensors of a weights file, checked against the crc32 in its header (when it has one); a
    truncated, edited or unreadable file is a :class:`CheckpointError` naming it."""
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            recorded = (f.metadata() or {}).get(CRC_KEY)
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iteration)
    except Exception as e:  # safetensors raises several types on truncated or edited files
        raise CheckpointError(f"{path}: unreadable ({e})") from e
    if recorded is not None and str(tensors_crc(tensors)) != recorded:
        raise CheckpointError(f"{path}: damaged or edited (its tensors do not match the crc32 in its header)")
    if str(map_location) != "cpu":
        tensors = {k: v.to(map_location) for k, v in tensors.items()}
    return tensors


def checkpoint_dir(path: str | Path, what: str = "checkpoint") -> Path:
    """The checkpoint directory a module loads from, given a module's run dir (its ``ckpt/`` is taken), a
    ``ckpt/`` dir (its ``latest``) or one ``step_*`` dir; a missing path is a :class:`CheckpointError`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{what} {str(path)!r}: no such directory")
    if (path / "ckpt").is_dir() and not (path / "latest").exists() and not (path / "meta.json").exists():
        path = path / "ckpt"
    return path


# a policy checkpoint's record of the init states its training demos started from, per task:
# {"libero_10/5": [0, 1, ...]} (flip_rl/evaluation/train_states.py refuses to evaluate there)
TRAIN_INIT_STATES = "train_init_states"
# top-level config keys that say where a checkpoint came from, not what it is
PROVENANCE_KEYS = ("tasks", TRAIN_INIT_STATES)


def config_mismatches(
    saved: Mapping[str, Any], current: Mapping[str, Any], ignore: tuple[str, ...] = PROVENANCE_KEYS
) -> list[str]:
    """Human-readable list of the keys whose values differ between two (nested) configs, leaving out the
    top-level ``ignore`` keys (the tasks a policy was trained on may grow when it is fine-tuned on more)."""
    a = _flatten({k: v for k, v in saved.items() if k not in ignore})
    b = _flatten({k: v for k, v in current.items() if k not in ignore})
    diffs = []
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<missing>") != b.get(k, "<missing>"):
            diffs.append(f"{k}: checkpoint has {a.get(k, '<missing>')!r}, expected {b.get(k, '<missing>')!r}")
    return diffs


class CheckpointManager:
    """Saves and restores named modules and optimizers under ``directory``; keeps the ``keep`` newest."""

    def __init__(
        self,
        directory: str | Path,
        config: Mapping[str, Any] | None = None,
        keep: int = 2,
        net_view: RecordView = net_record,
    ):
        self.directory = Path(directory)
        self.config = dict(config or {})
        self.keep = keep
        self.net_view = net_view  # what load(check_config=True) compares (see load_checkpoint)

    def clean_incomplete(self) -> list[Path]:
        """Remove temporary directories left by a checkpoint write that was killed; returns them."""
        stale = [p for p in self.directory.glob(".step_*") if p.is_dir()] if self.directory.exists() else []
        for p in stale:
            shutil.rmtree(p, ignore_errors=True)
        return stale

    def latest(self) -> Path | None:
        """Path of the newest complete checkpoint, or None."""
        pointer = self.directory / "latest"
        if not pointer.exists():
            return None
        path = self.directory / pointer.read_text().strip()
        return path if (path / "meta.json").exists() else None

    def save(
        self,
        step: int,
        modules: Mapping[str, nn.Module],
        optimizers: Mapping[str, Any] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write checkpoint ``step`` (atomically; see the module docstring) and make it ``latest``. A failed
        write (disk full, file-size limit) removes what it wrote and raises one :class:`CheckpointError`;
        the previous checkpoint stays ``latest``."""
        name = f"step_{step:08d}"
        final = self.directory / name
        existed = final.exists()
        try:
            with atomic_dir(final) as tmp:
                tensors = {}
                for mname, module in modules.items():
                    tensors.update(module_tensors(module, f"{mname}."))
                write_weights(tmp / WEIGHTS, tensors)
                files = {}
                if optimizers:
                    torch.save({k: o.state_dict() for k, o in optimizers.items()}, tmp / OPTIM)
                    files[OPTIM] = {"crc32": _file_crc(tmp / OPTIM)}
                meta = {
                    "step": int(step),
                    "config": self.config,
                    "modules": sorted(modules),
                    "extra": dict(extra or {}),
                    "files": files,
                }
                (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
            write_text_atomic(self.directory / "latest", name)
        except Exception as e:
            pointer = self.directory / "latest"
            if not existed and not (pointer.exists() and pointer.read_text().strip() == name):
                shutil.rmtree(final, ignore_errors=True)  # complete, but never made latest
            kept = self.latest()
            raise CheckpointError(
                f"{final}: could not write the checkpoint ({describe_io_error(e)}); "
                + (f"{kept} is still the latest" if kept else "there is no earlier checkpoint")
            ) from e
        self._prune(keep_name=name)
        return final

    def _prune(self, keep_name: str) -> None:
        ckpts = sorted(p for p in self.directory.glob("step_*") if p.is_dir())
        for old in ckpts[: max(0, len(ckpts) - self.keep)]:
            if old.name != keep_name:
                shutil.rmtree(old, ignore_errors=True)

    def load(
        self,
        modules: Mapping[str, nn.Module],
        optimizers: Mapping[str, Any] | None = None,
        path: str | Path | None = None,
        check_config: bool = True,
        map_location: str | torch.device = "cpu",
    ) -> dict[str, Any]:
        """Load weights (and optimizer state) into the given objects; returns the checkpoint's meta dict.
        ``check_config``: the checkpoint's config record must match :attr:`config` as seen through
        :attr:`net_view` (see :func:`load_checkpoint`)."""
        path = Path(path) if path is not None else self.latest()
        if path is None:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        expected = self.config if check_config else None
        return load_checkpoint(path, modules, optimizers, expected, map_location, net_view=self.net_view)


def read_meta(path: str | Path) -> dict[str, Any]:
    """The meta.json of a checkpoint directory (or of a manager directory's latest checkpoint)."""
    path = Path(path)
    if (path / "latest").exists():
        path = path / (path / "latest").read_text().strip()
    meta_file = path / "meta.json"
    if not meta_file.exists():
        raise CheckpointError(f"{path}: not a flip_rl checkpoint (no meta.json)")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{meta_file}: corrupted meta.json ({e})") from e
    if not isinstance(meta, dict) or not isinstance(meta.get("config", {}), dict):
        raise CheckpointError(f"{meta_file}: corrupted meta.json (not a checkpoint record)")
    return meta


def load_checkpoint(
    path: str | Path,
    modules: Mapping[str, nn.Module],
    optimizers: Mapping[str, Any] | None = None,
    expected_config: Mapping[str, Any] | None = None,
    map_location: str | torch.device = "cpu",
    *,
    net_view: RecordView = net_record,
) -> dict[str, Any]:
    """Load a checkpoint directory into ``modules``; raise :class:`CheckpointError` naming any mismatch.

    With ``expected_config``, the checkpoint's config record must match it in what ``net_view`` keeps of
    both (default :func:`flip_rl.config.net_record`: the ``net`` fields of each module section, the other
    entries whole; ``dict``: the whole record): a difference there is one :class:`CheckpointError` naming each key.
    Other differences (evaluation, loss, training settings) are no error; :func:`config_mismatches` of the
    returned ``meta["config"]`` and ``expected_config`` lists them."""
    path = Path(path)
    if (path / "latest").exists():
        path = path / (path / "latest").read_text().strip()
    meta = read_meta(path)
    if expected_config is not None:
        diffs = config_mismatches(net_view(meta.get("config", {})), net_view(expected_config))
        if diffs:
            raise CheckpointError(
                f"{path}: checkpoint was written for another network (evaluation, loss and training settings "
                "may change; these may not):\n  " + "\n  ".join(diffs)
            )
    weights = path / WEIGHTS
    tensors = read_weights(weights, map_location)
    for mname, module in modules.items():
        prefix = f"{mname}."
        state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        if not state:
            raise CheckpointError(f"{path}: no weights for module {mname!r} (has {meta.get('modules')})")
        try:
            module.load_state_dict(state)
        except RuntimeError as e:
            raise CheckpointError(
                f"{path}: weights of {mname!r} do not fit the model built from {path / 'meta.json'} "
                f"({weights} was written for another config?): {e}"
            ) from e
    if optimizers:
        optim_file = path / OPTIM
        if optim_file.exists():
            recorded = (meta.get("files") or {}).get(OPTIM, {}).get("crc32")
            if recorded is not None and _file_crc(optim_file) != recorded:
                raise CheckpointError(
                    f"{optim_file}: damaged or edited (does not match its crc32 in meta.json)"
                )
            try:
                states = torch.load(optim_file, map_location=map_location, weights_only=True)
                for k, o in optimizers.items():
                    if k in states:
                        o.load_state_dict(states[k])
            except Exception as e:  # torch raises several types on damaged files and mismatched states
                raise CheckpointError(f"{optim_file}: unreadable or not for these optimizers ({e})") from e
    return meta
