import json

import pytest
import torch
from tensordict import TensorDict

from flip_rl.config import load_config
from flip_rl.data.schema import ACTION, ACTION_MASK, HISTORY_PROPRIO, PROPRIO
from flip_rl.errors import InputError
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.trainers.checkpoint import CheckpointError
from flip_rl.trainers.policy import action_stats, evaluate, load_policy, train

torch.set_num_threads(1)


class FakeClipStore:
    """The ClipStore contract over ``n`` synthetic one-chunk episodes; the last ``n_val`` are the val split.

    Actions are a per-sample random walk, so chunks differ and must be told apart from the inputs.
    """

    def __init__(self, n=6, n_val=1, seed=0, mask_tail=0):
        g = torch.Generator().manual_seed(seed)
        kw = {"history": 2, "horizon": 4, "views": 2, "image_size": 32, "grid": 4}
        self.pool = make_synthetic_sample(n, action_horizon=16, generator=g, **kw)
        self.pool[ACTION] = torch.randn(n, 16, 7, generator=g).cumsum(1) * 0.1
        if mask_tail:
            self.pool[ACTION_MASK][:, -mask_tail:] = False
            self.pool[ACTION][:, -mask_tail:] = 100.0  # padding must not enter the statistics
        self.n, self.n_val = n, n_val
        # what a ClipStore says of its samples (the trainer builds the policy's dims from its DataSpec)
        self.meta = {
            "image_size": 32,
            "views": 2,
            "grid": 4,
            "horizon": 4,
            "embedding_dim": 16,
            "proprio_dim": 9,
        }
        self.history, self.action_horizon = 2, 16

    def episode_ids(self, split="train"):
        ids = list(range(self.n))
        return ids[: self.n - self.n_val] if split == "train" else ids[self.n - self.n_val :]

    def episode(self, eid):
        row = self.pool[eid]
        proprio = row[HISTORY_PROPRIO][-1:].expand(16, -1)
        return TensorDict(
            {ACTION: row[ACTION], ACTION_MASK: row[ACTION_MASK], PROPRIO: proprio}, batch_size=[16]
        )

    def sample(self, batch_size, split="train", generator=None):
        ids = torch.tensor(self.episode_ids(split))
        return self.pool[ids[torch.randint(len(ids), (batch_size,), generator=generator)]].clone()


def _cfg(steps=60, **extra):
    overrides = {
        "policy.hidden": 32,
        "policy.depth": 2,
        "policy.heads": 2,
        "policy.random_shift": 0,
        "policy.inference_steps": 4,
        "policy.eval_batches": 1,
        "policy.eval_steps_sweep": "[1,4]",
        "policy.train.steps": steps,
        "policy.train.batch_size": 8,
        "policy.train.lr": 1e-3,
        "policy.train.ema_decay": 0.9,
        "policy.train.logger": "''",
        **extra,
    }
    return load_config("tiny", [f"{k}={v}" for k, v in overrides.items()])


def test_action_stats_use_labelled_rows_only():
    store = FakeClipStore(mask_tail=4)
    low, high = action_stats(store)
    acts = store.pool[ACTION][:5, :12].reshape(-1, 7)
    torch.testing.assert_close(low, acts.min(0).values)
    torch.testing.assert_close(high, acts.max(0).values)


def test_action_stats_without_actions_is_an_error():
    store = FakeClipStore()
    store.pool[ACTION_MASK][:] = False
    with pytest.raises(InputError, match="action-labelled"):
        action_stats(store)


def test_train_checkpoint_load_and_evaluate(tmp_path):
    store = FakeClipStore(n=5, n_val=1)
    cfg = _cfg(steps=60)
    summary = train(cfg, store, str(tmp_path / "run"), progress=False)
    assert summary["steps"] == 60
    assert summary["last_loss"] < summary["first_loss"]
    assert {"action_mse", "baseline_mean_action_mse"} <= set(summary["val"])

    policy = load_policy(tmp_path / "run", cfg=cfg.policy)
    assert not policy.training
    torch.testing.assert_close(policy.normalizer.low, torch.tensor(summary["action_low"]))
    torch.testing.assert_close(policy.normalizer.high, torch.tensor(summary["action_high"]))
    batch = store.sample(2, "val")
    assert policy(batch)[ACTION].shape == (2, 16, 7)

    result = evaluate(cfg, store, str(tmp_path / "run" / "ckpt"), out_dir=str(tmp_path / "eval"))
    assert set(result["by_steps"]) == {"1", "4"}
    assert result["action_mse"] == pytest.approx(summary["val"]["action_mse"])  # same held-out chunks
    saved = json.loads((tmp_path / "eval" / "policy_eval.json").read_text())
    assert saved["by_steps"]["4"]["action_mse"] == pytest.approx(result["action_mse"])


def test_training_resumes_and_runtime_fields_may_change(tmp_path):
    store = FakeClipStore(n=4, n_val=1)
    train(_cfg(steps=10), store, str(tmp_path), progress=False)
    summary = train(_cfg(steps=20, **{"policy.inference_steps": 2}), store, str(tmp_path), progress=False)
    assert summary["steps_this_run"] == 10
    with pytest.raises(CheckpointError, match="hidden"):
        train(_cfg(steps=30, **{"policy.hidden": 64}), store, str(tmp_path), progress=False)


def test_load_policy_rejects_missing_or_foreign_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        load_policy(tmp_path / "missing")
    other = tmp_path / "other" / "step_00000001"
    other.mkdir(parents=True)
    (other / "meta.json").write_text(json.dumps({"step": 1, "config": {"action": {}}}))
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        load_policy(other)


def test_training_learns_the_chunks(tmp_path):
    store = FakeClipStore(n=4, n_val=0)
    store.episode_ids = lambda split="train": [0, 1, 2, 3]  # held-out = the training chunks: an overfit check
    summary = train(_cfg(steps=150, **{"policy.train.ema_decay": 0.8}), store, str(tmp_path), progress=False)
    val = summary["val"]
    assert val["action_mse"] < 0.3 * val["baseline_mean_action_mse"]


def test_train_from_a_clip_store_on_disk(tmp_path):
    from flip_rl.testing.stores import write_synthetic_store

    write_synthetic_store(tmp_path / "store", views=2, horizon=4, length=20)
    cfg = _cfg(steps=20, **{"annotate.horizon": 4})
    summary = train(cfg, str(tmp_path / "store"), str(tmp_path / "run"), progress=False)
    assert summary["steps"] == 20
    low, high = torch.tensor(summary["action_low"]), torch.tensor(summary["action_high"])
    assert (high[:2] > low[:2]).all() and (high[2:] == low[2:]).all()  # synthetic actions move in u, v only
    result = evaluate(cfg, str(tmp_path / "store"), str(tmp_path / "run"))
    assert result["variant"] == "fv" and result["chunks"] == 8


def test_a_checkpoint_written_before_the_encoder_options_loads_as_it_was_built(tmp_path):
    """A checkpoint whose config predates image_encoder / global_condition / normalize_proprio / denoiser
    rebuilds the patch encoder without proprio scaling and the transformer denoiser it was trained with; a config edited to another encoder than its
    weights is one CheckpointError naming the file."""
    legacy = {
        "policy.image_encoder": "patch",
        "policy.global_condition": "false",
        "policy.normalize_proprio": "false",
        "policy.denoiser": "transformer",
    }
    train(_cfg(steps=2, **legacy), FakeClipStore(), str(tmp_path / "p"), progress=False)
    meta_file = next((tmp_path / "p" / "ckpt").glob("step_*/meta.json"))
    meta = json.loads(meta_file.read_text())
    for key in (
        *("image_encoder", "global_condition", "normalize_proprio", "encoder_channels", "keypoints"),
        *("denoiser", "unet_channels", "unet_cond"),
    ):
        meta["config"]["policy"].pop(key)
    meta_file.write_text(json.dumps(meta))
    policy = load_policy(tmp_path / "p")
    assert policy.cfg.image_encoder == "patch" and policy.network.proprio_normalizer is None
    assert policy.cfg.denoiser == "transformer" and policy.network.unet is None
    meta["config"]["policy"]["image_encoder"] = "keypoints"
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="weights.safetensors|meta.json|step_"):
        load_policy(tmp_path / "p")


def test_the_recorded_tasks_do_not_block_resuming(tmp_path):
    """A checkpoint records the tasks it was trained on; resuming where that record is absent or differs (a
    checkpoint written before it existed, a store that gained a task) is not refused for it."""
    from flip_rl.checkpoint import config_mismatches

    saved = {"policy": {"hidden": 32}, "tasks": ["libero_10/5"]}
    assert config_mismatches(saved, {"policy": {"hidden": 32}}) == []
    assert config_mismatches(saved, {"policy": {"hidden": 32}, "tasks": ["libero_10/0", "libero_10/5"]}) == []
    assert config_mismatches(saved, {"policy": {"hidden": 64}, "tasks": ["libero_10/5"]}) == [
        "policy.hidden: checkpoint has 32, expected 64"
    ]
