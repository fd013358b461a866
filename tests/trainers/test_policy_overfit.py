"""The action path end to end: a policy trained on one short episode reproduces that episode's actions.

The episode's actions change along it (a turning direction, the gripper closing half-way), so the policy
has to read its observations to get them right; a misaligned history, a broken normaliser or a wrong
chunk index makes the open-loop error of the trained policy as large as an untrained one's."""

import math

import pytest
import torch

from flip_rl.config import load_config
from flip_rl.data.schema import ACTION
from flip_rl.data.store import ClipStore
from flip_rl.evaluation.policy_diagnostics import open_loop_errors
from flip_rl.testing.stores import synthetic_episode
from flip_rl.trainers.policy import load_policy, train

torch.set_num_threads(1)


def _store(path):
    store = ClipStore.create(
        path,
        image_size=32,
        views=["view0"],
        grid=4,
        horizon=4,
        proprio_dim=9,
        language_encoder="hash:16",
        val_episodes_per_task=0,
        capacity=64,
        history=2,
        action_horizon=8,
        tracker="synthetic",
    )
    rows = synthetic_episode(24, image_size=32, grid=4, horizon=4, proprio_dim=9)
    t = torch.arange(24, dtype=torch.float32)
    action = torch.zeros(24, 7)
    action[:, 0] = torch.cos(2 * math.pi * t / 24)
    action[:, 1] = torch.sin(2 * math.pi * t / 24)
    action[:, 6] = torch.where(t >= 12, 1.0, -1.0)
    rows.set(ACTION, action)
    store.add_episode(rows, language="overfit", success=True, source="synthetic/overfit")
    return store


@pytest.mark.parametrize(
    "encoder, denoiser", [("keypoints", "transformer"), ("patch", "transformer"), ("patch", "unet")]
)
def test_policy_overfits_one_episode(tmp_path, encoder, denoiser):
    """Also the guard of the proprio normaliser: this episode's proprio moves by ~0.03 over its length, and
    without ``normalize_proprio`` the same training leaves the open-loop error at ~0.3 (the mean action's)."""
    store = _store(tmp_path / "store")
    overrides = [
        "policy.variant=dp",
        f"policy.image_encoder={encoder}",
        f"policy.denoiser={denoiser}",
        "policy.unet_channels=[16,32]",
        "policy.unet_cond=32",
        "policy.encoder_channels=[8,16]",
        "policy.keypoints=8",
        "policy.hidden=32",
        "policy.depth=2",
        "policy.heads=2",
        "policy.action_horizon=8",
        "policy.n_action_steps=4",
        "policy.random_shift=0",
        "policy.inference_steps=4",
        "policy.eval_batches=1",
        "policy.eval_steps_sweep=[4]",
        "policy.train.steps=300",
        "policy.train.batch_size=16",
        "policy.train.lr=2e-3",
        "policy.train.ema_decay=0.9",
        "policy.train.logger=''",
        "policy.normalize_proprio=true",
        "policy.global_condition=true",
        "data.history=2",
    ]
    cfg = load_config("tiny", overrides)
    eid = store.episode_ids("train")[0]
    train(cfg, store, str(tmp_path / "policy"), progress=False)
    policy = load_policy(tmp_path / "policy", cfg=cfg.policy)
    fitted = open_loop_errors(policy, store, [eid])
    torch.manual_seed(0)
    untrained = load_policy(tmp_path / "policy", cfg=cfg.policy)
    for p in untrained.network.parameters():
        torch.nn.init.normal_(p, std=0.02)
    before = open_loop_errors(untrained, store, [eid])
    assert fitted["mse"] < 0.05, fitted["mse"]
    assert fitted["mse"] < 0.2 * before["mse"]
    assert fitted["gripper_agreement"] > 0.9
