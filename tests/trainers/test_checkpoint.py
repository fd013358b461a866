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


# -- a checked load compares the network-defining part of the record only (flip_rl.config.net_record) -------


def _policy_record(**policy):
    import dataclasses

    from flip_rl.config import PolicyConfig

    # the whole section, its nested TrainConfig included: what a record may hold at most
    return {"policy": dataclasses.asdict(PolicyConfig(**policy)), "shapes": {"history": 2}}


@pytest.mark.parametrize(
    "changed",
    [{"inference_steps": 3}, {"train": {"lr": 1e-2}}],  # an eval-lifetime field; a train-lifetime one
    ids=["eval", "train"],
)
def test_a_changed_eval_or_train_setting_loads(tmp_path, changed):
    from flip_rl.config import TrainConfig

    model = nn.Linear(3, 2)
    CheckpointManager(tmp_path, config=_policy_record()).save(1, {"model": model})
    if "train" in changed:
        changed = {"train": TrainConfig(**changed["train"])}
    expected = _policy_record(**changed)
    other = nn.Linear(3, 2)
    meta = load_checkpoint(tmp_path, {"model": other}, expected_config=expected)
    torch.testing.assert_close(other.weight, model.weight)
    assert meta["step"] == 1
    mgr = CheckpointManager(tmp_path, config=expected)
    assert mgr.load({"model": nn.Linear(3, 2)})["step"] == 1  # check_config=True
    # a view of the whole record compares every setting
    with pytest.raises(CheckpointError, match="policy.(inference_steps|train.lr)"):
        load_checkpoint(tmp_path, {"model": nn.Linear(3, 2)}, expected_config=expected, net_view=dict)


def test_a_changed_net_field_is_refused_naming_it_and_only_it(tmp_path):
    CheckpointManager(tmp_path, config=_policy_record()).save(1, {"model": nn.Linear(3, 2)})
    expected = _policy_record(hidden=32, inference_steps=3)
    with pytest.raises(CheckpointError, match=r"policy\.hidden: checkpoint has 96, expected 32") as e:
        load_checkpoint(tmp_path, {"model": nn.Linear(3, 2)}, expected_config=expected)
    assert "inference_steps" not in str(e.value)
    with pytest.raises(CheckpointError, match=r"policy\.hidden"):
        CheckpointManager(tmp_path, config=expected).load({"model": nn.Linear(3, 2)})
