"""Value training/eval: checkpoints with EMA weights, reload from the saved config, language swap, eval files."""

from __future__ import annotations

import json

import pytest
import torch

from flip_rl.config import load_config
from flip_rl.data.value_samples import view_pixels
from flip_rl.errors import InputError
from flip_rl.testing.toy_episodes import make_toy_store
from flip_rl.trainers.checkpoint import CheckpointError, read_meta
from flip_rl.trainers.value import evaluate, load_value_module, train

SMALL = [
    "value.conv_channels=[8,16,16]",
    "value.frame_dim=32",
    "value.embed_dim=16",
    "value.language_hidden=32",
    "value.train.logger=''",
    "value.train.ema_decay=0.9",
    "value.val_batches=1",
]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def store():
    return make_toy_store(tasks=2, episodes_per_task=3, val_per_task=1, failures_per_task=1, length=12)


@pytest.fixture(scope="module")
def trained(store, tmp_path_factory):
    run = tmp_path_factory.mktemp("value_run")
    overrides = [
        "value.clip_length=1",
        "value.train.steps=80",
        "value.train.batch_size=16",
        "value.train.lr=1e-3",
    ]
    cfg = load_config("tiny", SMALL + overrides)
    result = train(cfg, store, run)
    return cfg, run, result


def test_training_writes_a_checkpoint_and_held_out_metrics(trained):
    cfg, run, result = trained
    assert result["steps"] == 80 and (run / "ckpt" / "latest").exists()
    assert result["last_loss"] < result["first_loss"]
    for k in ("loss_vip_image", "spearman", "drop_fraction", "tv_over_range", "success_auc"):
        assert k in result["val"]


def test_swapping_the_language_lowers_the_value_of_the_goal_frame(trained, store):
    _, run, _ = trained
    value = load_value_module(run)
    for eid in store.episode_ids("val"):
        rows = store.episode(eid)
        if not bool(rows["success"].any()):
            continue
        task = int(rows["task_index"][0])
        goal = view_pixels(rows, 0)[-1:][None, :, None]  # 1×1×1×3×H×W
        own = value.score(goal, store.language_table[task][None])
        other = value.score(goal, store.language_table[1 - task][None])
        assert own.item() > other.item() + 5.0  # 18 to 40 over toy-store seeds 0-4


def test_load_value_module_rebuilds_the_ema_weights(trained):
    _, run, _ = trained
    from flip_rl.trainers.checkpoint import load_checkpoint

    a = load_value_module(run)
    b = load_value_module(run / "ckpt")
    meta_dir = run / "ckpt" / (run / "ckpt" / "latest").read_text().strip()
    c = load_value_module(meta_dir)
    x = torch.randint(0, 256, (2, 3, 1, 3, 32, 32), dtype=torch.uint8)
    lang = torch.randn(2, 16)
    assert torch.equal(a.score(x, lang), b.score(x, lang)) and torch.equal(a.score(x, lang), c.score(x, lang))
    raw = load_value_module(run)
    load_checkpoint(meta_dir, {"model": raw})  # the non-averaged weights differ from the EMA ones
    assert not torch.equal(raw.score(x, lang), a.score(x, lang))
    assert not a.training


def test_evaluate_writes_metrics_and_a_plot(trained, store, tmp_path):
    cfg, run, _ = trained
    out = evaluate(cfg, store, run / "ckpt", out_dir=tmp_path)
    assert out["n_failures"] == 2 and 0.0 <= out["success_auc"] <= 1.0
    assert -1.0 <= out["spearman"] <= 1.0
    saved = json.loads((tmp_path / "value_metrics.json").read_text())
    assert saved["clip_length"] == 1
    assert (tmp_path / "value_curves.png").read_bytes()[:4] == b"\x89PNG"
    (spearman,) = out["targets"]
    assert spearman["value"] == out["spearman"] and spearman["met"] == (out["spearman"] >= 0.8)
    assert saved["targets"] == out["targets"]


def test_evaluate_adds_the_rollouts_auc_to_the_targets(trained, store, capsys):
    cfg, run, _ = trained

    def scores(module, store):
        return {"success_scores": [1.0 + i for i in range(10)], "failure_scores": [-1.0] * 10 + [99.0]}

    out = evaluate(cfg, store, run / "ckpt", rollout_scores=scores)
    assert out["rollout_auc"] == pytest.approx(100 / 110)  # 100 of 110 pairs: each success beats ten failures
    assert [t["name"] for t in out["targets"]] == ["Spearman with time", "rollout ROC-AUC"]
    assert out["targets"][1]["met"]
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert (
        line.startswith("value: Spearman with time ")
        and "rollout ROC-AUC 0.91 vs chance 0.50 (target ≥ 0.9: yes)" in line
    )

    def too_few(module, store):
        return {"success_scores": [1.0] * 10, "failure_scores": [0.0] * 4}

    with pytest.raises(InputError, match="got 10 successful and 4 failed"):
        evaluate(cfg, store, run / "ckpt", rollout_scores=too_few)


def test_training_resumes_from_the_latest_checkpoint(store, tmp_path):
    cfg = load_config(
        "tiny", SMALL + ["value.clip_length=2", "value.train.steps=3", "value.train.batch_size=4"]
    )
    train(cfg, store, tmp_path)
    cfg.value.train.steps = 5
    again = train(cfg, store, tmp_path)
    assert again["steps"] == 5 and again["steps_this_run"] == 2


def test_a_run_from_before_pairing_resumes_and_records_the_sampling_it_continues_with(store, tmp_path):
    small = SMALL + ["value.clip_length=2", "value.train.batch_size=4"]
    legacy = ["value.pairing=one_step", "value.random_start=false"]
    train(load_config("tiny", small + legacy + ["value.train.steps=2"]), store, tmp_path)
    ckpt = tmp_path / "ckpt"
    meta_file = ckpt / (ckpt / "latest").read_text().strip() / "meta.json"
    meta = json.loads(meta_file.read_text())
    del meta["config"]["value"]["pairing"]  # as a checkpoint written before the field existed
    meta_file.write_text(json.dumps(meta))
    assert load_value_module(tmp_path).clip_length == 2  # the saved config without the field still loads
    # pairing / random_start are loss settings: a resume with today's defaults continues and records them
    again = train(load_config("tiny", small + ["value.train.steps=3"]), store, tmp_path)
    assert again["steps"] == 3 and again["steps_this_run"] == 1
    assert any(c.startswith("value.pairing: checkpoint has '<missing>'") for c in again["resume_changes"])
    assert read_meta(ckpt)["config"]["value"]["pairing"] == "next_segment"
    with pytest.raises(CheckpointError, match="value.clip_length: checkpoint has 2, expected 3"):
        train(load_config("tiny", small + ["value.clip_length=3", "value.train.steps=4"]), store, tmp_path)


def test_bad_paths_are_clear_errors(tmp_path):
    cfg = load_config("tiny", SMALL)
    with pytest.raises(InputError, match="missing_store'?: no such store"):
        train(cfg, tmp_path / "missing_store", tmp_path / "run")
    with pytest.raises(CheckpointError, match="no such directory"):
        load_value_module(tmp_path / "nothing")


def test_trains_on_a_clip_store_on_disk(tmp_path):
    from flip_rl.testing.stores import write_synthetic_store

    write_synthetic_store(tmp_path / "store", tasks=2, episodes_per_task=2, length=8, image_size=32)
    cfg = load_config("tiny", SMALL + ["value.train.steps=2", "value.train.batch_size=4"])
    result = train(cfg, str(tmp_path / "store"), tmp_path / "run")
    assert result["steps"] == 2
    out = evaluate(cfg, str(tmp_path / "store"), tmp_path / "run")
    assert out["split"] == "val" and out["n_failures"] == 0 and out["success_auc"] != out["success_auc"]


@pytest.mark.slow
def test_clip_level_curves_rise_on_held_out_toy_demos(store, tmp_path):
    cfg = load_config("tiny", ["value.train.logger=''", "value.train.steps=200"])  # the tiny preset itself
    result = train(cfg, store, tmp_path)
    assert result["val"]["spearman"] > 0.9
    assert result["val"]["goal_margin_vs_other_language"] > 5.0
