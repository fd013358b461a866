"""Command-line checks shared by the training benchmarks (``benchmarks/{action,dynamics,policy,value}.py``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def resolve_store(p: argparse.ArgumentParser, path: str) -> Path:
    """``--store``: a clip store, or a recipe run directory holding one in ``store/``; else ``p.error``."""
    for candidate in (Path(path), Path(path) / "store"):
        if (candidate / "store.json").exists():
            return candidate
    p.error(
        f"--store {path}: neither a clip store (no store.json) nor a recipe run directory with store/; "
        "make one with `python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate]`"
    )


def check_work_dir(p: argparse.ArgumentParser, path: str) -> Path:
    """``--run-dir``: the benchmark's own folder, never a recipe run directory or a store; else ``p.error``."""
    work = Path(path)
    if (work / "stages").is_dir() or (work / "config.json").exists() or (work / "store.json").exists():
        p.error(f"--run-dir {path}: a recipe run directory or a store; name a folder of this benchmark's own")
    return work
