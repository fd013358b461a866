"""The latent autoencoder of the dynamics module: frames ↔ unit-variance latents.

Three kinds (``AutoencoderConfig.kind``):

- ``kl``: a small diffusers ``AutoencoderKL`` built from the config and trained here
  (``flip-rl train autoencoder``); 64 px frames → 4×16×16 latents with the tiny preset.
- ``pretrained``: ``AutoencoderKL.from_pretrained(pretrained_path)`` (a local SD/SDXL VAE folder).
- ``pixel``: no network; the latent is the frame itself in [-1, 1] (for very small images).

Latents are ``(posterior mean - shift) · scale`` with a scalar ``shift``/``scale`` estimated on data
(:meth:`LatentAutoencoder.fit_scale`) and saved as buffers, so the diffusion model sees ~unit variance.
The architecture (the diffusers config dict) is saved with checkpoints, so a checkpoint rebuilds without
the original pretrained folder.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from diffusers import AutoencoderKL
from torch import nn

from flip_rl.config import AutoencoderConfig, config_from_dict
from flip_rl.errors import InputError
from flip_rl.modules.pretrained import Pretrained, network_section

KINDS = ("kl", "pretrained", "pixel")


def kl_architecture(cfg: AutoencoderConfig, image_size: int) -> dict[str, Any]:
    """The diffusers ``AutoencoderKL`` config dict of the ``kl`` kind."""
    n = len(cfg.block_out_channels)
    return {
        "in_channels": 3,
        "out_channels": 3,
        "down_block_types": ["DownEncoderBlock2D"] * n,
        "up_block_types": ["UpDecoderBlock2D"] * n,
        "block_out_channels": list(cfg.block_out_channels),
        "layers_per_block": cfg.layers_per_block,
        "latent_channels": cfg.latent_channels,
        "norm_num_groups": cfg.norm_num_groups,
        "sample_size": image_size,
        "mid_block_add_attention": cfg.mid_attention,
    }


def to_unit_range(pixels: torch.Tensor) -> torch.Tensor:
    """uint8 (or float in [0, 255]) frames → float32 in [-1, 1]."""
    return pixels.float() / 127.5 - 1.0


def to_uint8(frames: torch.Tensor) -> torch.Tensor:
    """Float frames in [-1, 1] → uint8 in [0, 255] (clamped, rounded)."""
    return ((frames.float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)


class LatentAutoencoder(Pretrained, nn.Module):
    """Encodes N×3×H×W frames (uint8 or [-1, 1] float) to N×C×h×w unit-variance latents and back.

    Args:
        cfg: the autoencoder section.
        image_size: H = W of the frames (the ``kl`` kind's architecture depends on it).
        architecture: a diffusers ``AutoencoderKL`` config dict to rebuild from (checkpoints pass it);
            default: from ``cfg`` (``kl``), from ``cfg.pretrained_path`` (``pretrained``).
    """

    def __init__(self, cfg: AutoencoderConfig, image_size: int, architecture: dict[str, Any] | None = None):
        super().__init__()
        if cfg.kind not in KINDS:
            raise InputError(f"autoencoder.kind={cfg.kind!r}; expected one of {KINDS}")
        self.cfg = cfg
        self.kind = cfg.kind
        self.image_size = image_size
        self.vae: AutoencoderKL | None = None
        if cfg.kind == "pixel":
            self.architecture: dict[str, Any] = {}
        elif architecture is not None:
            self.vae = AutoencoderKL.from_config(architecture)
        elif cfg.kind == "kl":
            self.vae = AutoencoderKL(**kl_architecture(cfg, image_size))
        else:
            if not cfg.pretrained_path:
                raise InputError(
                    "autoencoder.kind='pretrained' needs autoencoder.pretrained_path (a local folder)"
                )
            try:
                self.vae = AutoencoderKL.from_pretrained(cfg.pretrained_path, local_files_only=True)
            except (OSError, ValueError) as e:
                raise InputError(
                    f"autoencoder.pretrained_path={cfg.pretrained_path!r}: not a diffusers AutoencoderKL "
                    f"folder ({e})"
                ) from e
        if self.vae is not None:
            self.architecture = {
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dict(self.vae.config).items()
                if not k.startswith("_")
            }
        self.register_buffer("shift", torch.zeros(()))
        self.register_buffer("scale", torch.ones(()))

    # -- shapes -------------------------------------------------------------------------------------
    @property
    def downsample(self) -> int:
        """Spatial reduction factor H / h."""
        if self.vae is None:
            return 1
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def latent_channels(self) -> int:
        return 3 if self.vae is None else int(self.vae.config.latent_channels)

    def latent_shape(self, height: int, width: int | None = None) -> tuple[int, int, int]:
        """(C, h, w) of the latents of an H×W frame."""
        width = height if width is None else width
        d = self.downsample
        if height % d or width % d:
            raise InputError(f"frames of {height}×{width} px: both sides must be divisible by {d}")
        return self.latent_channels, height // d, width // d

    # -- encode / decode ----------------------------------------------------------------------------
    def encode_raw(self, frames: torch.Tensor, sample: bool = False) -> torch.Tensor:
        """Frames N×3×H×W → unscaled latents (posterior mean, or a sample) N×C×h×w."""
        if frames.dim() != 4 or frames.shape[1] != 3:
            raise InputError(f"autoencoder input: expected N×3×H×W frames, got shape {tuple(frames.shape)}")
        x = to_unit_range(frames) if frames.dtype == torch.uint8 else frames.float()
        if self.vae is None:
            return x
        dist = self.vae.encode(x).latent_dist
        return dist.sample() if sample else dist.mean

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames N×3×H×W (uint8, or float in [-1, 1]) → scaled latents N×C×h×w (deterministic)."""
        return (self.encode_raw(frames) - self.shift) * self.scale

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Scaled latents N×C×h×w → frames N×3×H×W, float in (about) [-1, 1]."""
        z = latents / self.scale + self.shift
        if self.vae is None:
            return z
        return self.vae.decode(z).sample

    def encode_frames(self, frames: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """Any ``...×3×H×W`` frames → ``...×C×h×w`` scaled latents, encoded in chunks, no grad."""
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        with torch.no_grad():
            out = torch.cat([self.encode(flat[i : i + chunk]) for i in range(0, flat.shape[0], chunk)])
        return out.reshape(*lead, *out.shape[1:])

    def decode_frames(self, latents: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """Any ``...×C×h×w`` scaled latents → ``...×3×H×W`` uint8 frames, decoded in chunks, no grad."""
        lead = latents.shape[:-3]
        flat = latents.reshape(-1, *latents.shape[-3:])
        with torch.no_grad():
            out = torch.cat(
                [to_uint8(self.decode(flat[i : i + chunk])) for i in range(0, flat.shape[0], chunk)]
            )
        return out.reshape(*lead, *out.shape[1:])

    # -- save_pretrained / from_pretrained (flip_rl.modules.pretrained) ------------------------------
    pretrained_kind = "an autoencoder"
    pretrained_keys = ("autoencoder", "image_size", "architecture")

    def pretrained_config(self) -> dict[str, Any]:
        """The config section (less its training settings), H and the diffusers architecture dict."""
        section = network_section(self.cfg)
        return {"autoencoder": section, "image_size": self.image_size, "architecture": self.architecture}

    @classmethod
    def build_pretrained(cls, config: dict[str, Any], source: Path) -> LatentAutoencoder:
        """An untrained autoencoder of the saved architecture (no ``pretrained_path`` read)."""
        acfg = config_from_dict(AutoencoderConfig, config["autoencoder"])
        return cls(acfg, int(config["image_size"]), architecture=config["architecture"] or None)

    @torch.no_grad()
    def fit_scale(self, batches: Iterable[torch.Tensor]) -> tuple[float, float]:
        """Set ``shift`` = mean and ``scale`` = 1 / std of the unscaled latents of the given frame batches."""
        total, total_sq, count = 0.0, 0.0, 0
        for frames in batches:
            z = self.encode_raw(frames.reshape(-1, *frames.shape[-3:])).double()
            total += float(z.sum())
            total_sq += float((z * z).sum())
            count += z.numel()
        if count == 0:
            raise InputError("fit_scale: no frames given")
        mean = total / count
        std = max((total_sq / count - mean * mean) ** 0.5, 1e-6)
        self.shift.fill_(mean)
        self.scale.fill_(1.0 / std)
        return mean, 1.0 / std


def load_autoencoder(ckpt: str | Path, device: str | torch.device = "cpu") -> LatentAutoencoder:
    """The autoencoder of a checkpoint (a run dir, its ``ckpt`` dir, or a step dir; EMA weights) or of a
    pretrained directory, rebuilt from its saved architecture (:meth:`LatentAutoencoder.from_pretrained`)."""
    return LatentAutoencoder.from_pretrained(ckpt, device)
