"""``flip-rl viz WHAT ...``: dispatches to ``flip_rl.viz.<what>.cli(args)`` (flows, values, ...)."""

from __future__ import annotations

import argparse
import importlib

from flip_rl.errors import InputError


def cli_viz(args: argparse.Namespace) -> int:
    """Run the ``cli(args)`` of the module named by ``args.what`` (e.g. flip_rl/viz/flows.py)."""
    try:
        module = importlib.import_module(f"flip_rl.viz.{args.what}")  # only the viz module named
    except ModuleNotFoundError as e:
        if e.name != f"flip_rl.viz.{args.what}":
            raise
        raise InputError(f"viz {args.what!r}: no module flip_rl/viz/{args.what}.py") from None
    return int(module.cli(args) or 0)
