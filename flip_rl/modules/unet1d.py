"""Diffusion Policy's convolutional denoiser: a 1-D U-Net over the action chunk, FiLM-conditioned.

Chi et al.'s ``ConditionalUnet1D``: the noisy chunk B×Ta×A is read as A channels over Ta time steps; every
residual block applies FiLM (a per-channel scale and bias) computed from one global condition vector
(diffusion timestep code + observation features). Temporal convolutions make neighbouring actions of a chunk
smooth by construction, which the DP paper found robust across tasks without tuning.
"""

from __future__ import annotations

import torch
from torch import nn

from flip_rl.errors import InputError


def _conv_block(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish()
    )


class FiLMResidualBlock1D(nn.Module):
    """Two conv blocks; the condition scales and shifts every channel between them. B×C_in×T → B×C_out×T."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int = 5, groups: int = 8):
        super().__init__()
        self.block1 = _conv_block(c_in, c_out, kernel, groups)
        self.block2 = _conv_block(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        h = self.block2(h * (1 + scale) + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser B×Ta×A (+ condition B×C) → B×Ta×A.

    ``channels``: widths of the levels (each after the first halves Ta; Ta must divide by 2^(levels-1)).
    """

    def __init__(
        self,
        action_dim: int,
        action_horizon: int,
        cond_dim: int,
        channels: list[int],
        kernel: int = 5,
        groups: int = 8,
    ):
        super().__init__()
        if not channels or any(c % groups for c in channels):
            raise InputError(f"policy.unet_channels={channels}: expected widths divisible by {groups}")
        if action_horizon % (2 ** (len(channels) - 1)):
            raise InputError(
                f"policy.action_horizon={action_horizon}: the U-Net's {len(channels)} levels need a multiple of "
                f"{2 ** (len(channels) - 1)}"
            )
        widths = [action_dim, *channels]
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            last = i == len(channels) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResidualBlock1D(c_in, c_out, cond_dim, kernel, groups),
                        FiLMResidualBlock1D(c_out, c_out, cond_dim, kernel, groups),
                        nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = channels[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock1D(mid, mid, cond_dim, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for c_out, c_skip in zip(reversed(channels[:-1]), reversed(channels[1:]), strict=True):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResidualBlock1D(2 * c_skip, c_out, cond_dim, kernel, groups),
                        FiLMResidualBlock1D(c_out, c_out, cond_dim, kernel, groups),
                        nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            _conv_block(channels[0], channels[0], kernel, groups), nn.Conv1d(channels[0], action_dim, 1)
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = x.transpose(1, 2)  # B×A×Ta
        skips = []
        for block1, block2, downsample in self.down:
            h = block2(block1(h, cond), cond)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, cond)
        for block1, block2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(block2(block1(h, cond), cond))
        return self.final(h).transpose(1, 2)
