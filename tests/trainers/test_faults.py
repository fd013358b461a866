"""SIGKILL a training run mid-epoch and mid-checkpoint-write; the last good checkpoint must load and resume."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from flip_rl.trainers.checkpoint import CheckpointManager
from flip_rl.trainers.trainer import TrainConfig, Trainer

WORKER = Path(__file__).with_name("fault_worker.py")
WIDTH = 2_000_000 // 16  # ~2M parameters: ~8 MB per checkpoint, so writes take a while


def _start(run_dir):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, str(WORKER), str(run_dir), str(WIDTH)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _wait_for(pred, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.005)
    return False


def _resume_and_check(run_dir):
    model = nn.Sequential(nn.Linear(8, WIDTH), nn.Linear(WIDTH, 8))
    mgr = CheckpointManager(Path(run_dir) / "ckpt")
    latest = mgr.latest()
    assert latest is not None
    step = int(latest.name.split("_")[1])

    class Loss(nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, batch):
            return TensorDict({"loss_mse": (self.model(batch["x"]) - batch["x"]).pow(2).mean()}, [])

    cfg = TrainConfig(steps=step + 2, batch_size=4, ckpt_every=1000, logger="")
    trainer = Trainer(
        "fault",
        model,
        Loss(),
        lambda n: TensorDict({"x": torch.randn(n, 8)}, [n]),
        cfg,
        run_dir,
        progress=False,
    )
    out = trainer.train()
    assert out["steps"] == step + 2 and out["steps_this_run"] == 2
    return step


@pytest.mark.parametrize("moment", ["mid_epoch", "mid_checkpoint_write"])
def test_sigkill_then_resume(tmp_path, moment):
    ckpt = tmp_path / "ckpt"
    proc = _start(tmp_path)
    want_tmp = moment == "mid_checkpoint_write"
    try:
        assert _wait_for(lambda: (ckpt / "latest").exists()), proc.stderr.read().decode()[-2000:]
        # kill while a temporary (incomplete) checkpoint directory exists, or while none does
        hit = _wait_for(lambda: any(p.name.endswith(".tmp") for p in ckpt.iterdir()) == want_tmp, timeout=60)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert hit, f"never caught the worker {moment}"
    leftovers = [p for p in ckpt.iterdir() if p.name.endswith(".tmp")]
    if want_tmp:
        assert leftovers, "expected an incomplete temporary checkpoint after the kill"
    step = _resume_and_check(tmp_path)
    assert step >= 2
    # stale temporary directories were cleaned up on resume
    assert not [p for p in leftovers if p.exists()]
