"""Action-module training: a few steps on a synthetic clip store, checkpoint, reload (EMA), resume, evaluate."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from flip_rl.config import load_config
from flip_rl.data.schema import FLOW_POINTS
from flip_rl.errors import InputError
from flip_rl.modules.action import PRED_POINTS, FlowCVAE
from flip_rl.modules.action_diffusion import FlowDiffusion
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers.action import evaluate, load_action_module, train
from flip_rl.trainers.checkpoint import CheckpointError

torch.set_num_threads(1)

SMALL = [
    "action.hidden=32",
    "action.enc_layers=1",
    "action.dec_layers=1",
    "action.heads=2",
    "action.val_batches=1",
    "action.eval_samples=2",
    "action.diffusion_inference_steps=2",
    "action.train.batch_size=4",
    "action.train.steps=4",
    "action.train.ckpt_every=2",
    "action.train.log_every=2",
    "data.history=2",
]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s", views=2, horizon=4, grid=4, image_size=32, history=2
    )


@pytest.mark.parametrize("variant", ["cvae", "diffusion"])
def test_train_checkpoint_reload_evaluate(store, tmp_path: Path, variant: str, capsys) -> None:
    cfg = load_config("tiny", SMALL + [f"action.variant={variant}", "annotate.horizon=4"])
    result = train(cfg, store, tmp_path / "run", progress=False)
    assert result["steps"] == 4 and result["last_loss"] is not None
    assert {
        "ade_moving",
        "ltdr_moving",
        "ade_all",
        "ms_per_sample",
        "ade_all_best",
        "sample_spread_px",
    } <= set(result["val"])
    assert (tmp_path / "run" / "logs").exists()

    module = load_action_module(tmp_path / "run")
    assert isinstance(module, FlowDiffusion if variant == "diffusion" else FlowCVAE)
    assert not module.training
    batch = store.sample(3, split="val", generator=torch.Generator().manual_seed(0))
    out = module(batch.clone())
    assert out[PRED_POINTS].shape == batch[FLOW_POINTS].shape

    metrics = evaluate(cfg, store, tmp_path / "run" / "ckpt", out_dir=tmp_path / "eval")
    printed = capsys.readouterr().out
    assert "ADE(moving)" in printed
    assert (tmp_path / "eval" / "action_eval.json").exists()
    assert metrics["variant"] == variant and metrics["ade_all"] >= 0
    # the targets against the static prediction and the mean sample, printed as one line
    assert [t["baseline_name"] for t in metrics["targets"]] == ["static", "mean sample"]
    assert metrics["num_samples"] == 2 and metrics["ade_all_best"] <= metrics["ade_all_mean_sample"] + 1e-6
    assert metrics["targets"][0]["baseline"] == pytest.approx(metrics["ade_moving_static"], nan_ok=True)
    line = next(x for x in printed.splitlines() if x.startswith("action: "))
    assert "vs static" in line and "(target ≤ 0.7 × static: " in line and " | best-of-N ADE(all) " in line
    from flip_rl import cli

    argv = ["eval", "action", "--store", str(store.path), "--ckpt", str(tmp_path / "run" / "ckpt")]
    assert cli.main([*argv, *SMALL, f"action.variant={variant}", "annotate.horizon=4"]) == 0
    assert line in capsys.readouterr().out.splitlines()  # the same line from `flip-rl eval action`


def test_action_targets_on_known_figures() -> None:
    from flip_rl.trainers.action import action_targets

    figures = {"ade_moving": 3.0, "ade_moving_static": 5.0, "ade_all_best": 1.0, "ade_all_mean_sample": 1.05}
    static, spread = action_targets(figures)
    assert static["met"] and static["target"] == "≤ 0.7 × static"  # 3.0 ≤ 3.5
    assert not spread["met"]  # 1.0 > 0.9 × 1.05: the samples barely differ
    one_sample = action_targets({"ade_moving": 4.0, "ade_moving_static": 5.0})
    assert (
        not one_sample[0]["met"]
        and not one_sample[1]["met"]
        and one_sample[1]["value"] != one_sample[1]["value"]
    )


def test_resume_continues_from_the_last_checkpoint(store, tmp_path: Path) -> None:
    cfg = load_config("tiny", SMALL + ["annotate.horizon=4"])
    train(cfg, store, tmp_path / "run", progress=False)
    more = load_config("tiny", [*SMALL, "annotate.horizon=4", "action.train.steps=6"])
    result = train(more, store, tmp_path / "run", progress=False)
    assert result["steps"] == 6 and result["steps_this_run"] == 2


def test_reload_rejects_other_checkpoints(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError):
        load_action_module(tmp_path / "nothing")


def test_missing_store_is_named(tmp_path: Path) -> None:
    cfg = load_config("tiny", SMALL)
    with pytest.raises(InputError, match="clip store"):
        train(cfg, tmp_path / "absent", tmp_path / "run", progress=False)
