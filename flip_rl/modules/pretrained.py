"""``save_pretrained`` / ``from_pretrained`` for the module classes, on one loading rule.

A pretrained directory holds one module::

    <dir>/
      weights.safetensors   the module's state_dict (crc32 of its tensors in the header, as a checkpoint's)
      config.json           {"format": "flip_rl.pretrained", "version": 1, "class": "<class name>",
                             "config": <what rebuilds the network>}

``config`` has the layout of the ``config`` record in a training checkpoint's ``meta.json`` for the same
module (network section + data dims), so one hook per class, :meth:`Pretrained.build_pretrained`, rebuilds
the network from either. :meth:`Pretrained.from_pretrained` takes a pretrained directory or a training
checkpoint (a module's run dir, its ``ckpt/`` or one ``step_*`` dir), whose EMA weights it loads.

    policy.save_pretrained("exports/policy")
    policy = PlanConditionedDiffusionPolicy.from_pretrained("exports/policy", device="cuda")
    value = LIVValue.from_pretrained("runs/tiny/value")          # a training run: its latest EMA weights
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import torch
from torch import nn

from flip_rl.checkpoint import (
    PROVENANCE_KEYS,
    WEIGHTS,
    CheckpointError,
    checkpoint_dir,
    load_checkpoint,
    module_tensors,
    read_meta,
    read_weights,
    write_weights,
)
from flip_rl.config import section
from flip_rl.io import atomic_dir, describe_io_error

CONFIG = "config.json"
FORMAT = "flip_rl.pretrained"
VERSION = 1
EMA = "ema"  # the module name a training checkpoint holds the EMA weights under

P = TypeVar("P", bound="Pretrained")


@dataclass(frozen=True)
class PretrainedSource:
    """Where a module is loaded from: ``path`` (a pretrained directory or one ``step_*`` checkpoint), its
    network ``config`` and whether it is a training ``checkpoint`` (weights under ``"ema."``)."""

    path: Path
    config: dict[str, Any]
    checkpoint: bool

    @property
    def config_file(self) -> Path:
        return self.path / ("meta.json" if self.checkpoint else CONFIG)


def network_section(cfg: Any) -> dict[str, Any]:
    """A module's config dataclass as a dict without its ``train`` settings: what a checkpoint or pretrained
    record stores (``net``, ``loss`` and ``eval`` fields: a loaded module keeps its sampling settings, e.g.
    ``dynamics.num_inference_steps``). A resume or a checkpoint load compares only its ``net`` fields
    (:func:`flip_rl.config.net_record`)."""
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k != "train"}


def net_section(cfg: Any) -> dict[str, Any]:
    """The ``net`` fields of a module config (:func:`flip_rl.config.section`): what a resume must match."""
    return section(cfg, "net")


def is_pretrained_dir(path: str | Path) -> bool:
    """Whether ``path`` is a directory written by :meth:`Pretrained.save_pretrained` (it has ``config.json``)."""
    return (Path(path) / CONFIG).is_file()


def _read_config(path: Path) -> dict[str, Any]:
    file = path / CONFIG
    try:
        doc = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{file}: unreadable or corrupted {CONFIG} ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("config"), dict):
        raise CheckpointError(
            f"{file}: not a flip_rl pretrained config (expected {{'format': {FORMAT!r}, 'class', 'config'}})"
        )
    if int(doc.get("version", 0)) > VERSION:
        raise CheckpointError(
            f"{file}: pretrained format version {doc['version']}, newer than this flip_rl's ({VERSION})"
        )
    return doc["config"]


def resolve_source(path: str | Path, what: str = "checkpoint") -> PretrainedSource:
    """The directory a module loads from and its config: a pretrained directory, or a training checkpoint
    (a run dir holding ``ckpt/``, a ``ckpt/`` dir holding ``latest`` — resolved once, here — or a ``step_*``
    dir holding ``meta.json``). Anything else is a :class:`CheckpointError` naming ``path`` and ``what``."""
    path = checkpoint_dir(path, what)
    if (path / "latest").exists() or (path / "meta.json").exists():
        if (path / "latest").exists():
            path = path / (path / "latest").read_text().strip()
        return PretrainedSource(path, read_meta(path).get("config", {}), checkpoint=True)
    if is_pretrained_dir(path):
        return PretrainedSource(path, _read_config(path), checkpoint=False)
    raise CheckpointError(
        f"{what} {str(path)!r}: neither a pretrained directory ({CONFIG} + {WEIGHTS}) nor a training "
        "checkpoint (a run dir holding ckpt/, a ckpt/ dir holding latest, or a step_* dir holding meta.json)"
    )


def read_provenance(path: str | Path) -> dict[str, Any]:
    """What a checkpoint or pretrained directory records of its training data (``tasks``,
    ``train_init_states``: :data:`~flip_rl.checkpoint.PROVENANCE_KEYS`); {} where it records none or is not
    readable here (loading it names the problem)."""
    try:
        config = resolve_source(path).config
    except CheckpointError:
        return {}
    return {k: config[k] for k in PROVENANCE_KEYS if k in config}


def load_weights(module: nn.Module, source: PretrainedSource) -> None:
    """Load ``source``'s weights into ``module`` (a checkpoint's EMA weights); a missing, damaged or
    mismatched weights file is a :class:`CheckpointError` naming it."""
    if source.checkpoint:
        load_checkpoint(source.path, {EMA: module}, map_location="cpu")
        return
    weights = source.path / WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"{source.path}: pretrained directory without {WEIGHTS}")
    state = read_weights(weights)
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(
            f"{weights}: weights do not fit the model built from {source.config_file} "
            f"(written for another config?): {e}"
        ) from e


class Pretrained:
    """Mixin giving a module class ``save_pretrained`` / ``from_pretrained``.

    A class sets :attr:`pretrained_kind` (``"a policy"``: messages say "not a policy checkpoint"),
    :attr:`pretrained_keys` (the config keys it rebuilds from) and implements :meth:`pretrained_config`
    and :meth:`build_pretrained`.
    """

    pretrained_kind: ClassVar[str] = "a module"
    pretrained_keys: ClassVar[tuple[str, ...]] = ()

    def pretrained_config(self) -> dict[str, Any]:
        """JSON-able record of the network config and data dims that :meth:`build_pretrained` reads."""
        raise NotImplementedError

    @classmethod
    def build_pretrained(cls, config: dict[str, Any], source: Path, **runtime: Any) -> nn.Module:
        """An untrained module built from ``config`` (read from ``source``), ``runtime`` settings applied."""
        raise NotImplementedError

    @classmethod
    def pretrained_what(cls) -> str:
        """``"policy checkpoint"``: how messages name what was expected at a path."""
        return cls.pretrained_kind.split(" ", 1)[-1] + " checkpoint"

    @classmethod
    def pretrained_source(cls, path: str | Path) -> PretrainedSource:
        """:func:`resolve_source` of ``path``, refused unless its config holds :attr:`pretrained_keys`."""
        source = resolve_source(path, cls.pretrained_what())
        if not set(cls.pretrained_keys) <= set(source.config):
            where = "checkpoint" if source.checkpoint else "pretrained directory"
            raise CheckpointError(
                f"{source.path}: not {cls.pretrained_kind} {where} (config keys {sorted(source.config)})"
            )
        return source

    @classmethod
    def from_pretrained(
        cls: type[P], path: str | Path, device: str | torch.device = "cpu", **runtime: Any
    ) -> P:
        """The module saved at ``path`` (a pretrained directory or a training checkpoint: its EMA weights),
        rebuilt from its stored config, on ``device``, in eval mode. ``runtime``: class-specific settings
        that do not change the network (e.g. the policy's ``cfg`` for its DDIM steps)."""
        source = cls.pretrained_source(path)
        module = cls.build_pretrained(source.config, source.path, **runtime)
        if not isinstance(module, cls):
            raise CheckpointError(f"{source.path}: holds a {type(module).__name__}, not a {cls.__name__}")
        load_weights(module, source)
        return module.to(device).eval()

    def save_pretrained(
        self,
        directory: str | Path,
        dtype: torch.dtype | None = None,
        provenance: dict[str, Any] | None = None,
    ) -> Path:
        """Write ``directory/{weights.safetensors, config.json}`` atomically (the directory appears or is
        replaced whole); returns it. An existing directory that is not a pretrained one is refused.
        ``dtype`` (e.g. ``torch.float16``): the float32 tensors are stored in it (half the bytes; float64
        ones, such as normaliser statistics, stay); :meth:`from_pretrained` loads them into the module's own
        dtype. ``provenance``: a training record whose ``tasks`` / ``train_init_states`` the directory keeps
        (:func:`read_provenance`), so that evaluation can refuse other tasks and the training states."""
        if not isinstance(self, nn.Module):
            raise TypeError(f"{type(self).__name__}.save_pretrained: not a torch module")
        directory = Path(directory)
        if directory.exists() and not is_pretrained_dir(directory):
            if not directory.is_dir() or any(directory.iterdir()):
                raise CheckpointError(
                    f"{directory}: exists and is not a pretrained directory; not replacing it"
                )
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "class": type(self).__name__,
            "config": {
                **self.pretrained_config(),
                **{k: v for k, v in (provenance or {}).items() if k in PROVENANCE_KEYS},
            },
        }
        tensors = module_tensors(self)
        if dtype is not None:
            if not dtype.is_floating_point:
                raise CheckpointError(f"save_pretrained: dtype={dtype}; expected a floating-point dtype")
            tensors = {k: v.to(dtype) if v.dtype == torch.float32 else v for k, v in tensors.items()}
            doc["weights_dtype"] = str(dtype).removeprefix("torch.")
        text = json.dumps(doc, indent=2, default=str)
        try:
            with atomic_dir(directory) as tmp:
                write_weights(tmp / WEIGHTS, tensors)
                (tmp / CONFIG).write_text(text)
        except Exception as e:  # OSError, or safetensors' own error on a full disk
            raise CheckpointError(f"{directory}: could not write the module ({describe_io_error(e)})") from e
        return directory
