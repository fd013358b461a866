"""Every module's trainer under torchrun (2 CPU processes, gloo): `flip-rl train MODULE` as the README says."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers.distributed import rank_seed
from flip_rl.trainers.trainer import _takes_rank

MODULES = [
    "action",
    pytest.param("autoencoder", marks=pytest.mark.slow),
    pytest.param("dynamics", marks=pytest.mark.slow),
    pytest.param("value", marks=pytest.mark.slow),
    pytest.param("policy", marks=pytest.mark.slow),
]


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("ddp") / "store"
    write_synthetic_store(path, tasks=2, episodes_per_task=3, image_size=32, views=2, grid=4, horizon=8)
    return path


@pytest.mark.parametrize("module", MODULES)
def test_trainer_runs_under_torchrun(tmp_path, store_path, module, free_port):
    run_dir = tmp_path / module
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        f"--master_port={free_port}",
        "-m",
        "flip_rl",
        "train",
        module,
        "--store",
        str(store_path),
        "--run-dir",
        str(run_dir),
        f"{module}.train.steps=2",
        f"{module}.train.batch_size=4",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert (run_dir / "ckpt" / "latest").read_text().startswith("step_")  # written once, by rank 0


def test_samplers_get_the_rank_when_they_take_it_and_their_own_seed(monkeypatch):
    assert _takes_rank(lambda n, rank=0: n) and _takes_rank(lambda n, rank: n)
    assert not _takes_rank(lambda n: n)  # one-argument samplers are called with the batch size only
    monkeypatch.delenv("RANK", raising=False)
    assert rank_seed(7) == 7  # one process: unchanged
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert rank_seed(7) != 7
