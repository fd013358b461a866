"""TorchRL's Ray-backed collector (``torchrl.collectors.distributed.RayCollector``) for flip_rl env factories.

    collector = make_ray_collector([ExpertEnvFactory(...), ...], expert_action_policy(), frames_per_batch=64)

One Ray actor per env factory, each running a TorchRL ``Collector`` over its own env; batches come back
first-ready, first-served (``sync=False``). With ``$RAY_ADDRESS`` set (or Ray already initialised in this
process) the actors go to that cluster; otherwise Ray is started locally, with at least one logical CPU per
worker so that no actor waits for a free core, and shut down with the collector. Ray is an optional
dependency (``pip install 'flip_rl[ray]'``); without it :func:`require_ray` raises an :class:`InputError`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import torch

from flip_rl.errors import InputError

BACKENDS = ("mp", "ray")


def require_ray() -> Any:
    """The ``ray`` module, or an :class:`InputError` saying how to install it."""
    try:
        import ray
    except ImportError as e:
        raise InputError(
            f"collect.backend=ray needs Ray, which is not installed ({e}); install the optional extra "
            "with `pip install 'flip_rl[ray]'` (or `pip install ray`), or use collect.backend=mp"
        ) from None
    return ray


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else an :class:`InputError`."""
    if backend not in BACKENDS:
        raise InputError(f"collect.backend must be one of {BACKENDS}, got {backend!r}")
    return backend


def ray_init_config(workers: int) -> dict[str, Any]:
    """``ray.init`` keywords: join ``$RAY_ADDRESS`` if set, else a local Ray with >= ``workers`` logical CPUs."""
    config: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if not os.environ.get("RAY_ADDRESS"):
        config["num_cpus"] = max(os.cpu_count() or 1, int(workers))
    return config


def make_ray_collector(
    env_factories: Sequence[Callable[[], Any]],
    policy: Any,
    *,
    frames_per_batch: int,
    trajs_per_batch: int | None = 1,
    cpus_per_worker: float = 1.0,
    total_frames: int = -1,
) -> Any:
    """A ``RayCollector`` with one remote ``Collector`` per factory (CPU actors). ``trajs_per_batch=1``
    yields one whole trajectory per batch (``traj_format="cat"``, as flip_rl's local collectors);
    ``total_frames=-1`` collects until the caller stops iterating."""
    require_ray()
    kwargs: dict[str, Any] = {}
    collector_kwargs: dict[str, Any] = {}
    if trajs_per_batch is not None:
        kwargs["trajs_per_batch"] = trajs_per_batch
        collector_kwargs["traj_format"] = "cat"
    # here only: torchrl.collectors.distributed warns about its deprecated weight updaters on import
    from torchrl.collectors.distributed import RayCollector

    collector = RayCollector(
        list(env_factories),
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=sys.maxsize if total_frames < 0 else total_frames,  # RayCollector stops at -1 at once
        collector_kwargs=collector_kwargs,
        remote_configs={"num_cpus": cpus_per_worker, "num_gpus": 0},
        ray_init_config=ray_init_config(len(env_factories)),
        sync=False,
        **kwargs,
    )
    if isinstance(policy, torch.nn.Module):
        collector.update_policy_weights_(policy)  # the actors start from this policy's weights
    return collector
