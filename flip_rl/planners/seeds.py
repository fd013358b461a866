"""Per-candidate seeds: the batched and the loop planner (and a plain rollout) draw identical noise.

Every random draw of a planning call is identified by (call, step, row, candidate, stream), where a row
is one beam of one env (row = env_index·B + beam) and the stream says what the draw is for. Each such
identity maps to its own integer seed, hence its own ``torch.Generator``: a candidate's noise does not
depend on which other candidates share a batched module call.
"""

from __future__ import annotations

import torch

ACTION_STREAM = 0  # the action module's latent z
DYNAMICS_STREAM = 1  # the dynamics module's initial noise (and ancestral noise)
CHOICE_STREAM = 2  # FLIP-NV's random picks

_MASK = (1 << 62) - 1


def _mix(*parts: int) -> int:
    """A deterministic 62-bit integer from a tuple of integers (splitmix64 steps)."""
    x = 0x9E3779B97F4A7C15
    for p in parts:
        x = (x ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        x = (x ^ (x >> 27)) * 0x94D049BB133111EB & 0xFFFFFFFFFFFFFFFF
        x ^= x >> 31
    return x & _MASK


class PlanSeeds:
    """Seeds for the draws of planning calls made from a base seed."""

    def __init__(self, base: int = 0) -> None:
        self.base = int(base)

    def candidates(self, call: int, step: int, rows: int, cands: int, stream: int) -> torch.Tensor:
        """rows×cands int64 seeds, one per (row, candidate) of one planning step."""
        seeds = [_mix(self.base, stream, call, step, r, a) for r in range(rows) for a in range(cands)]
        return torch.tensor(seeds, dtype=torch.int64).reshape(rows, cands)

    def generator(
        self, call: int, step: int, stream: int, device: torch.device | str = "cpu"
    ) -> torch.Generator:
        """One generator for a draw shared by the whole step (FLIP-NV's picks)."""
        return torch.Generator(device=device).manual_seed(_mix(self.base, stream, call, step, -1, -1))
