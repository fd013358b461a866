"""Config lifetimes: every module-config field is net, loss, train or eval; a resume compares the net ones."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from torch import nn

from flip_rl.config import (
    LIFETIMES,
    MODULE_CONFIGS,
    ActionConfig,
    ConfigError,
    PolicyConfig,
    TrainConfig,
    config_to_dict,
    lifetime,
    lifetime_fields,
    load_config,
    net_record,
    section,
)
from flip_rl.modules.policy import RUNTIME_FIELDS
from flip_rl.modules.pretrained import net_section, network_section
from flip_rl.trainers.checkpoint import CheckpointError, read_meta
from flip_rl.trainers.trainer import Trainer

torch.set_num_threads(1)


@pytest.mark.parametrize("name", sorted(MODULE_CONFIGS))
def test_every_field_has_exactly_one_lifetime(name: str) -> None:
    cls = MODULE_CONFIGS[name]
    names = [f.name for f in dataclasses.fields(cls)]
    by_lifetime = {w: lifetime_fields(cls, w) for w in LIFETIMES}
    assert sorted(sum(by_lifetime.values(), ())) == sorted(names)  # a partition: each field exactly once
    for f in dataclasses.fields(cls):
        assert f.metadata.get("lifetime", "net") in LIFETIMES, f.name
        if f.type in (TrainConfig, "TrainConfig"):
            assert lifetime(cls, f.name) == "train"
    assert "train" in by_lifetime["train"] and by_lifetime["net"], name
    cfg = cls()
    assert {k for w in LIFETIMES for k in section(cfg, w)} == set(names)


def test_the_classification_of_known_fields() -> None:
    assert lifetime(ActionConfig, "hidden") == "net"
    assert lifetime(ActionConfig, "eval_samples") == "eval"
    assert lifetime(ActionConfig, "ade_weight") == "loss"
    assert lifetime(PolicyConfig, "prediction_type") == "net"
    assert lifetime(PolicyConfig, "inference_steps") == "eval"
    assert lifetime(MODULE_CONFIGS["dynamics"], "num_inference_steps") == "eval"
    assert lifetime(MODULE_CONFIGS["dynamics"], "num_train_timesteps") == "net"
    assert lifetime(MODULE_CONFIGS["dynamics"], "flow_warp") == "net"
    assert lifetime(MODULE_CONFIGS["value"], "pairing") == "loss"
    with pytest.raises(ConfigError, match="no field"):
        lifetime(ActionConfig, "nope")
    with pytest.raises(ConfigError, match="unknown lifetime"):
        lifetime_fields(ActionConfig, "weights")


def test_the_layout_and_overrides_are_unchanged() -> None:
    cfg = load_config("tiny", ["policy.inference_steps=5", "action.eval_samples=3", "action.ade_weight=2"])
    assert cfg.policy.inference_steps == 5 and cfg.action.eval_samples == 3 and cfg.action.ade_weight == 2
    flat = config_to_dict(cfg)
    assert flat["policy"]["inference_steps"] == 5 and "net" not in flat["policy"]
    assert network_section(cfg.action) == {k: v for k, v in flat["action"].items() if k != "train"}
    assert "eval_samples" not in net_section(cfg.action) and "hidden" in net_section(cfg.action)


def test_policy_runtime_fields_are_the_fields_that_are_not_net() -> None:
    assert set(RUNTIME_FIELDS) == {f.name for f in dataclasses.fields(PolicyConfig)} - set(
        lifetime_fields(PolicyConfig, "net")
    )
    # the fields that were runtime before the lifetimes existed still are
    assert {"train", "n_action_steps", "inference_steps", "gripper_levels", "eval_batches"} <= set(
        RUNTIME_FIELDS
    )
    assert {"eval_steps_sweep", "acting_threads"} <= set(RUNTIME_FIELDS)


def test_net_record_cuts_module_sections_and_keeps_the_rest() -> None:
    old = {  # an old-style record: the section minus train, eval and loss fields in it
        "action": {**network_section(ActionConfig()), "removed_field": 1},
        "shapes": {"history": 2},
        "tasks": ["libero_10/0"],
    }
    cut = net_record(old)
    assert cut["shapes"] == {"history": 2} and cut["tasks"] == ["libero_10/0"]
    assert "eval_samples" not in cut["action"] and "ade_weight" not in cut["action"]
    assert cut["action"]["hidden"] == 64 and cut["action"]["removed_field"] == 1  # unknown: still compared
    assert old["action"]["eval_samples"] == 4  # the record itself is left alone


# -- resume: the Trainer compares net fields only (the action trainer passes this record) -----------------


class _Loss(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch):
        from tensordict import TensorDict

        err = (self.model(batch["x"]) - batch["x"].sum(-1, keepdim=True)).pow(2).mean()
        return TensorDict({"loss_mse": err}, [])


def _batch(n: int):
    from tensordict import TensorDict

    return TensorDict({"x": torch.randn(n, 3)}, [n])


def _train(run_dir: Path, steps: int, **action: object) -> dict:
    acfg = ActionConfig(**action)  # type: ignore[arg-type]
    model = nn.Linear(3, 1)
    tcfg = TrainConfig(steps=steps, batch_size=4, ckpt_every=2, log_every=2, logger="")
    record = {"action": network_section(acfg), "shapes": {"history": 2}}
    return Trainer(
        "action", model, _Loss(model), _batch, tcfg, run_dir, config=record, progress=False
    ).train()


def test_a_resume_with_changed_eval_and_loss_settings_proceeds_and_records_them(tmp_path: Path) -> None:
    _train(tmp_path, 2)
    out = _train(tmp_path, 4, eval_samples=7, ade_weight=0.5)
    assert out["steps"] == 4 and out["steps_this_run"] == 2
    assert sorted(c.split(":")[0] for c in out["resume_changes"]) == [
        "action.ade_weight",
        "action.eval_samples",
    ]
    saved = read_meta(tmp_path / "ckpt")["config"]["action"]
    assert saved["eval_samples"] == 7 and saved["ade_weight"] == 0.5  # the new checkpoint records them


def test_a_resume_with_a_changed_net_field_is_refused_naming_it(tmp_path: Path) -> None:
    _train(tmp_path, 2)
    with pytest.raises(CheckpointError, match=r"action\.hidden: checkpoint has 64, expected 32") as e:
        _train(tmp_path, 4, hidden=32, eval_samples=7)
    assert "eval_samples" not in str(e.value)  # only the net difference is named


def test_an_old_style_record_with_eval_fields_in_it_resumes_and_loads(tmp_path: Path) -> None:
    _train(tmp_path, 2)
    ckpt = tmp_path / "ckpt"
    meta_file = ckpt / (ckpt / "latest").read_text().strip() / "meta.json"
    meta = json.loads(meta_file.read_text())
    # as written before the split: a since-reclassified setting at another value, one the class lacks today
    meta["config"]["action"]["val_batches"] = 9
    meta["config"]["action"].pop("eval_samples")
    meta_file.write_text(json.dumps(meta))
    out = _train(tmp_path, 4)
    assert out["steps_this_run"] == 2
    assert any(c.startswith("action.eval_samples: checkpoint has '<missing>'") for c in out["resume_changes"])


def test_the_action_trainer_resumes_with_other_eval_and_loss_settings(tmp_path: Path) -> None:
    try:  # the synthetic store helper's home (flip_rl.testing, or flip_rl.data.store before it)
        from flip_rl.testing.stores import write_synthetic_store
    except ImportError:
        from flip_rl.data.store import write_synthetic_store
    from flip_rl.trainers.action import load_action_module, train

    store = write_synthetic_store(tmp_path / "s", views=2, horizon=4, grid=4, image_size=32, history=2)
    small = [
        "action.hidden=32",
        "action.enc_layers=1",
        "action.dec_layers=1",
        "action.heads=2",
        "action.val_batches=1",
        "action.eval_samples=2",
        "action.train.batch_size=4",
        "action.train.ckpt_every=2",
        "action.train.log_every=2",
        "data.history=2",
        "annotate.horizon=4",
    ]
    train(load_config("tiny", small + ["action.train.steps=2"]), store, tmp_path / "run", progress=False)
    changed = ["action.train.steps=3", "action.eval_samples=3", "action.kl_weight=0.01"]
    result = train(load_config("tiny", small + changed), store, tmp_path / "run", progress=False)
    assert result["steps"] == 3 and result["steps_this_run"] == 1
    assert load_action_module(tmp_path / "run").cfg.eval_samples == 3
    with pytest.raises(CheckpointError, match="action.hidden: checkpoint has 32, expected 48"):
        train(
            load_config("tiny", small + ["action.hidden=48", "action.train.steps=4"]),
            store,
            tmp_path / "run",
            progress=False,
        )
