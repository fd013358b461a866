"""torch.distributed set-up for ``torchrun``: gloo on CPU, nccl on GPU; no-ops in a single process."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def world_info() -> tuple[int, int]:
    """(rank, world_size) of this process; (0, 1) outside torchrun."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def init_distributed(device: str = "cpu") -> tuple[int, int, torch.device]:
    """Initialise the default process group from torchrun's environment if WORLD_SIZE > 1.

    Returns (rank, world_size, device); on CUDA each rank takes GPU ``LOCAL_RANK``.
    """
    rank, world = world_info()
    dev = torch.device(device)
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
        rank, world = dist.get_rank(), dist.get_world_size()
    if dev.type == "cuda" and world > 1:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(dev)
    return rank, world, dev


def is_main_process() -> bool:
    return world_info()[0] == 0


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def rank_seed(seed: int) -> int:
    """The seed of this process's sampling generator: ``seed`` on rank 0 (so a single process is unchanged),
    a different one on every other torchrun rank, so that each rank draws its own samples."""
    return int(seed) + 1000 * world_info()[0]
