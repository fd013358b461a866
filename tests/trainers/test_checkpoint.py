import pytest
import torch
from torch import nn

from flip_rl.trainers.checkpoint import CheckpointError, CheckpointManager, load_checkpoint


def test_save_load_roundtrip_and_pruning(tmp_path):
    model = nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters())
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    mgr = CheckpointManager(tmp_path, config={"hidden": 3}, keep=2)
    for step in (1, 2, 3):
        mgr.save(step, {"model": model}, {"optim": opt})
    assert sorted(p.name for p in tmp_path.glob("step_*")) == ["step_00000002", "step_00000003"]
    other = nn.Linear(3, 2)
    opt2 = torch.optim.AdamW(other.parameters())
    meta = mgr.load({"model": other}, {"optim": opt2})
    assert meta["step"] == 3
    torch.testing.assert_close(other.weight, model.weight)
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]


def test_config_mismatch_names_the_key(tmp_path):
    mgr = CheckpointManager(tmp_path, config={"hidden": 3, "heads": 1})
    mgr.save(1, {"model": nn.Linear(3, 2)})
    with pytest.raises(CheckpointError, match="hidden: checkpoint has 3, expected 4"):
        load_checkpoint(tmp_path, {"model": nn.Linear(3, 2)}, expected_config={"hidden": 4, "heads": 1})


def test_wrong_shape_and_truncated_file(tmp_path):
    mgr = CheckpointManager(tmp_path)
    path = mgr.save(1, {"model": nn.Linear(3, 2)})
    with pytest.raises(CheckpointError, match="do not fit"):
        mgr.load({"model": nn.Linear(5, 2)})
    weights = path / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="unreadable"):
        mgr.load({"model": nn.Linear(3, 2)})


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        CheckpointManager(tmp_path).load({"model": nn.Linear(1, 1)})
