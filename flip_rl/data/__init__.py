"""data: the annotated-clip schema, the clip store / replay-buffer factory, HDF5 import/export, language encoders.

``ClipStore`` and ``make_clip_buffer`` are re-exported lazily (importing the schema alone does not import
TorchRL). The synthetic stores of tests and benchmarks live in :mod:`flip_rl.testing`, not here.
"""

from __future__ import annotations

from typing import Any

_LAZY = {"ClipStore", "make_clip_buffer"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from flip_rl.data import store  # lazy: importing the schema alone loads no TorchRL

        return getattr(store, name)
    raise AttributeError(f"module 'flip_rl.data' has no attribute {name!r}")
