"""The latent autoencoder's loss: MSE reconstruction of [-1, 1] frames + β·KL of the posterior."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from flip_rl.errors import InputError
from flip_rl.modules.autoencoder import LatentAutoencoder, to_unit_range

FRAMES = "frames"


class AutoencoderLoss(LossModule):
    """``td["frames"]`` N×3×H×W uint8 → TensorDict(loss_recon, loss_kl, psnr) for a ``kl`` autoencoder.

    ``loss_recon`` is the mean squared error in [-1, 1] units of the decoded posterior sample;
    ``loss_kl`` = ``kl_weight`` · KL(q(z|x) || N(0, I)) summed over latent dimensions, mean over frames.
    """

    @dataclass
    class _AcceptedKeys:
        frames: NestedKey = FRAMES

    default_keys = _AcceptedKeys

    def __init__(self, autoencoder: LatentAutoencoder, kl_weight: float):
        super().__init__()
        if autoencoder.vae is None:
            raise InputError(f"AutoencoderLoss: autoencoder kind {autoencoder.kind!r} has nothing to train")
        self.autoencoder = autoencoder
        self.kl_weight = kl_weight

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        frames = tensordict.get(self.tensor_keys.frames)
        if frames.dim() != 4 or frames.shape[1] != 3:
            raise InputError(
                f"{self.tensor_keys.frames!r}: expected N×3×H×W frames, got {tuple(frames.shape)}"
            )
        x = to_unit_range(frames) if frames.dtype == torch.uint8 else frames.float()
        vae = self.autoencoder.vae
        posterior = vae.encode(x).latent_dist
        recon = vae.decode(posterior.sample()).sample
        mse = ((recon - x) ** 2).mean()
        psnr = 10 * torch.log10(4.0 / mse.detach().clamp_min(1e-10))  # [-1, 1] range: peak² = 4
        return TensorDict(
            {"loss_recon": mse, "loss_kl": self.kl_weight * posterior.kl().mean(), "psnr": psnr},
            batch_size=[],
        )
