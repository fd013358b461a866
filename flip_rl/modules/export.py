"""``flip-rl export``: a trained module's EMA weights as a pretrained directory (no optimizer state).

    flip-rl export policy --ckpt RUN/policy --out checkpoints/task5/policy_dp --dtype float16

The directory loads with the module's ``from_pretrained`` / ``load_*`` and anywhere a checkpoint is
accepted (``flip-rl eval policy --ckpt DIR``, ``load_world_model``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from flip_rl.errors import InputError
from flip_rl.modules.action import load_action_module
from flip_rl.modules.autoencoder import load_autoencoder
from flip_rl.modules.dynamics import load_dynamics_module
from flip_rl.modules.policy import load_policy
from flip_rl.modules.pretrained import read_provenance
from flip_rl.modules.value import load_value_module

LOADERS: dict[str, Callable[[str | Path], nn.Module]] = {
    "autoencoder": load_autoencoder,
    "action": load_action_module,
    "dynamics": load_dynamics_module,
    "value": load_value_module,
    "policy": load_policy,
}
DTYPES = {"float32": None, "float16": torch.float16, "bfloat16": torch.bfloat16}


def export_module(module: str, ckpt: str | Path, out: str | Path, dtype: str = "float32") -> Path:
    """Load ``module``'s checkpoint ``ckpt`` (a run dir, its ``ckpt/``, a ``step_*`` dir or a pretrained
    dir) and write its weights to the pretrained directory ``out`` in ``dtype``, with the tasks and training
    init states the checkpoint records; returns ``out``."""
    if module not in LOADERS:
        raise InputError(f"export: module {module!r}; expected one of {sorted(LOADERS)}")
    if dtype not in DTYPES:
        raise InputError(f"export: dtype {dtype!r}; expected one of {sorted(DTYPES)}")
    record = read_provenance(ckpt)
    return LOADERS[module](ckpt).save_pretrained(out, dtype=DTYPES[dtype], provenance=record)


def cli_export(args: argparse.Namespace) -> int:
    out = export_module(args.module, args.ckpt, args.out, args.dtype)
    size = sum(p.stat().st_size for p in Path(out).iterdir()) / 2**20
    print(f"exported {args.module} {args.ckpt} -> {out} ({args.dtype}, {size:.1f} MiB)")
    return 0
