import pytest
import torch
from tensordict import TensorDict

from flip_rl.config import AutoencoderConfig
from flip_rl.errors import InputError
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.objectives.autoencoder import FRAMES, AutoencoderLoss


def test_loss_terms_gradients_and_training_lowers_the_reconstruction_error():
    torch.manual_seed(0)
    ae = LatentAutoencoder(AutoencoderConfig(block_out_channels=[8, 8], norm_num_groups=4), 16)
    loss = AutoencoderLoss(ae, kl_weight=1e-6)
    frames = torch.zeros(4, 3, 16, 16, dtype=torch.uint8)
    frames[:, :, 4:10, 3:9] = 200
    td = TensorDict({FRAMES: frames}, batch_size=[4])
    out = loss(td)
    assert {"loss_recon", "loss_kl", "psnr"} <= set(out.keys())
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    first = out["loss_recon"].item()
    for _ in range(30):
        out = loss(td)
        opt.zero_grad()
        (out["loss_recon"] + out["loss_kl"]).backward()
        opt.step()
    assert out["loss_recon"].item() < 0.5 * first


def test_pixel_autoencoder_and_bad_frames_are_rejected():
    with pytest.raises(InputError, match="nothing to train"):
        AutoencoderLoss(LatentAutoencoder(AutoencoderConfig(kind="pixel"), 16), 1e-6)
    loss = AutoencoderLoss(
        LatentAutoencoder(AutoencoderConfig(block_out_channels=[8, 8], norm_num_groups=4), 16), 0.0
    )
    with pytest.raises(InputError, match="frames"):
        loss(TensorDict({FRAMES: torch.zeros(2, 16, 16)}, batch_size=[2]))
