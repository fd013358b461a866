"""Checkpoints: safetensors weights + torch (weights_only) optimizer state + JSON config, written atomically.

Layout of a checkpoint directory::

    ckpt/
      latest                  name of the newest complete checkpoint (written last, atomically)
      step_00001000/
        weights.safetensors   every module's state, keys "<module>.<param>"
        optim.pt              optimizer/scheduler states (loadable with torch.load(weights_only=True))
        meta.json             {"step", "config", "modules", "extra"}

A checkpoint directory only appears under its final name once complete, so a kill mid-write leaves the
previous one as ``latest``. Nothing is ever unpickled: safetensors for tensors, JSON for the rest.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from flip_rl.errors import InputError
from flip_rl.io import atomic_dir, write_text_atomic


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


def config_mismatches(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """Human-readable list of the keys whose values differ between two (nested) configs."""
    a, b = _flatten(saved), _flatten(current)
    diffs = []
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<missing>") != b.get(k, "<missing>"):
            diffs.append(f"{k}: checkpoint has {a.get(k, '<missing>')!r}, expected {b.get(k, '<missing>')!r}")
    return diffs


class CheckpointManager:
    """Saves and restores named modules and optimizers under ``directory``; keeps the ``keep`` newest."""

    def __init__(self, directory: str | Path, config: Mapping[str, Any] | None = None, keep: int = 2):
        self.directory = Path(directory)
        self.config = dict(config or {})
        self.keep = keep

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
        name = f"step_{step:08d}"
        final = self.directory / name
        with atomic_dir(final) as tmp:
            tensors = {}
            for mname, module in modules.items():
                for k, v in module.state_dict().items():
                    tensors[f"{mname}.{k}"] = v.detach().cpu().contiguous().clone()
            save_file(tensors, str(tmp / "weights.safetensors"))
            if optimizers:
                torch.save({k: o.state_dict() for k, o in optimizers.items()}, tmp / "optim.pt")
            meta = {
                "step": int(step),
                "config": self.config,
                "modules": sorted(modules),
                "extra": dict(extra or {}),
            }
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
        write_text_atomic(self.directory / "latest", name)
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
        """Load weights (and optimizer state) into the given objects; returns the checkpoint's meta dict."""
        path = Path(path) if path is not None else self.latest()
        if path is None:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        return load_checkpoint(path, modules, optimizers, self.config if check_config else None, map_location)


def read_meta(path: str | Path) -> dict[str, Any]:
    """The meta.json of a checkpoint directory (or of a manager directory's latest checkpoint)."""
    path = Path(path)
    if (path / "latest").exists():
        path = path / (path / "latest").read_text().strip()
    meta_file = path / "meta.json"
    if not meta_file.exists():
        raise CheckpointError(f"{path}: not a flip_rl checkpoint (no meta.json)")
    try:
        return json.loads(meta_file.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{meta_file}: corrupted meta.json ({e})") from e


def load_checkpoint(
    path: str | Path,
    modules: Mapping[str, nn.Module],
    optimizers: Mapping[str, Any] | None = None,
    expected_config: Mapping[str, Any] | None = None,
    map_location: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Load a checkpoint directory into ``modules``; raise :class:`CheckpointError` naming any mismatch."""
    path = Path(path)
    if (path / "latest").exists():
        path = path / (path / "latest").read_text().strip()
    meta = read_meta(path)
    if expected_config is not None:
        diffs = config_mismatches(meta.get("config", {}), expected_config)
        if diffs:
            raise CheckpointError(
                f"{path}: checkpoint was written for another configuration:\n  " + "\n  ".join(diffs)
            )
    try:
        tensors = load_file(str(path / "weights.safetensors"), device=str(map_location))
    except Exception as e:  # safetensors raises several types on truncated files
        raise CheckpointError(f"{path / 'weights.safetensors'}: unreadable ({e})") from e
    for mname, module in modules.items():
        prefix = f"{mname}."
        state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        if not state:
            raise CheckpointError(f"{path}: no weights for module {mname!r} (has {meta.get('modules')})")
        try:
            module.load_state_dict(state)
        except RuntimeError as e:
            raise CheckpointError(f"{path}: weights of {mname!r} do not fit the model: {e}") from e
    if optimizers:
        optim_file = path / "optim.pt"
        if optim_file.exists():
            states = torch.load(optim_file, map_location=map_location, weights_only=True)
            for k, o in optimizers.items():
                if k in states:
                    o.load_state_dict(states[k])
    return meta
