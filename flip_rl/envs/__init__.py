"""LIBERO environments (TorchRL and gymnasium), re-rendering from saved states, scripted experts.

Importing this package is cheap: it registers the gymnasium ids (``flip_rl/LIBERO-10-0`` …) and loads
LIBERO/TorchRL only when :func:`make_libero_env` or :class:`StateRenderer` is first used.
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "make_libero_env": "flip_rl.envs.libero",
    "FlipLiberoEnv": "flip_rl.envs.libero",
    "StateRenderer": "flip_rl.envs.replay",
    "LiberoGymEnv": "flip_rl.envs.gym_registration",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib  # lazy: import flip_rl.envs registers gym ids and loads no TorchRL

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'flip_rl.envs' has no attribute {name!r}")


try:
    from flip_rl.envs.gym_ids import register_gym_envs

    register_gym_envs()
except ImportError:  # gymnasium missing: TorchRL use is unaffected
    pass

__all__ = ["FlipLiberoEnv", "LiberoGymEnv", "StateRenderer", "make_libero_env"]
