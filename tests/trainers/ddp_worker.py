"""Trains a small MLP with the flip_rl Trainer; run alone or under torchrun (see test_distributed.py)."""

import sys

import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from torch import nn

from flip_rl.trainers.trainer import TrainConfig, Trainer

GLOBAL_BATCH = 8


class Loss(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return TensorDict({"loss_mse": (self.model(batch["x"]) - batch["y"]).pow(2).mean()}, [])


def global_batch(step: int) -> TensorDict:
    g = torch.Generator().manual_seed(step)
    x = torch.randn(GLOBAL_BATCH, 4, generator=g)
    return TensorDict({"x": x, "y": x.sum(-1, keepdim=True).sin()}, [GLOBAL_BATCH])


def main(run_dir: str, out: str) -> None:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 1))
    counter = {"step": 0}

    def sample(n, rank=0):
        batch = global_batch(counter["step"])
        counter["step"] += 1
        return batch[rank * n : (rank + 1) * n]

    cfg = TrainConfig(steps=15, batch_size=GLOBAL_BATCH, lr=1e-2, ckpt_every=10, logger="", grad_clip=0.0)
    trainer = Trainer("ddp", model, Loss(model), sample, cfg, run_dir, progress=False)
    trainer.train(resume=False)
    if trainer.rank == 0:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
