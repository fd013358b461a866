"""Trains forever (until killed) with frequent checkpoints of a large model; used by test_faults.py."""

import sys

import torch
from tensordict import TensorDict
from torch import nn

from flip_rl.trainers.trainer import TrainConfig, Trainer


class Loss(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return TensorDict({"loss_mse": (self.model(batch["x"]) - batch["x"]).pow(2).mean()}, [])


def main(run_dir: str, width: int) -> None:
    torch.set_num_threads(1)
    model = nn.Sequential(nn.Linear(8, width), nn.Linear(width, 8))

    def sample(n):
        return TensorDict({"x": torch.randn(n, 8)}, [n])

    cfg = TrainConfig(steps=10**9, batch_size=4, lr=1e-3, ckpt_every=2, logger="", keep_checkpoints=2)
    Trainer("fault", model, Loss(model), sample, cfg, run_dir, progress=False).train()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
