import json

import pytest
import torch

from flip_rl.config import load_config
from flip_rl.data.store import write_synthetic_store
from flip_rl.errors import InputError
from flip_rl.modules.dynamics import FUTURE_LATENTS, HISTORY_LATENTS, PRED_FUTURE_PIXELS
from flip_rl.trainers import dynamics as dyn_trainer

OVERRIDES = [
    "data.history=2",
    "autoencoder.block_out_channels=[8,8]",
    "autoencoder.norm_num_groups=4",
    "autoencoder.train.steps=4",
    "autoencoder.train.batch_size=8",
    "autoencoder.scale_batches=2",
    "autoencoder.val_batches=1",
    "dynamics.hidden=32",
    "dynamics.depth=2",
    "dynamics.heads=2",
    "dynamics.train.steps=3",
    "dynamics.train.batch_size=2",
    "dynamics.num_inference_steps=2",
    "dynamics.eval_clips=3",
    "dynamics.eval_batch=2",
]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    torch.set_num_threads(1)
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s", image_size=32, views=2, grid=4, horizon=4, history=2, future=4
    )


def test_latent_cache_matches_the_store_layout(store):
    cfg = load_config("tiny", OVERRIDES + ["autoencoder.kind=pixel"])
    from flip_rl.modules.autoencoder import LatentAutoencoder

    ae = LatentAutoencoder(cfg.autoencoder, 32)
    cache = dyn_trainer.LatentClipCache(store, ae, "train", history=2, horizon=4, progress=False)
    assert len(cache) == store.num_frames("train")
    b = cache.sample(5, torch.Generator().manual_seed(0))
    assert b[HISTORY_LATENTS].shape == (5, 2, 2, 3, 32, 32) and b[FUTURE_LATENTS].shape == (
        5,
        4,
        2,
        3,
        32,
        32,
    )
    # first frame of the first episode: history padded with frame 0, future = frames 1..4
    ep = store.episode(store.episode_ids("train")[0])
    i = torch.tensor([0])
    lat = ae.encode_frames(ep["obs", "pixels"][:5])
    assert torch.equal(cache.latents[cache.history_index[i]][0], lat[[0, 0]])
    assert torch.equal(cache.latents[cache.future_index[i]][0], lat[1:5])
    assert torch.equal(cache.points[0], ep["flow", "points"][0])


def test_train_load_and_evaluate_dynamics(store, tmp_path):
    cfg = load_config("tiny", OVERRIDES)
    run = tmp_path / "run" / "dynamics"
    out = dyn_trainer.train(cfg, store, run, progress=False)  # trains the autoencoder beside it first
    assert (tmp_path / "run" / "autoencoder" / "ckpt" / "latest").exists()
    assert out["steps"] == 3 and out["last_loss"] is not None and "psnr_mean" in out["val"]
    module = dyn_trainer.load_dynamics_module(run)
    assert module.shape_config() == {
        "image_size": 32,
        "views": 2,
        "history": 2,
        "horizon": 4,
        "embedding_dim": 16,
    }
    batch = store.sample(2, split="val")
    td = module.generate(batch.clone(), 2)
    assert td[PRED_FUTURE_PIXELS].shape == (2, 4, 2, 3, 32, 32)
    res = dyn_trainer.evaluate(cfg, store, run / "ckpt", out_dir=tmp_path / "eval")
    assert res["clips"] == 3 and {
        "psnr_mean",
        "ssim_mean",
        "latent_l2_mean",
        "ae_psnr_mean",
        "copy_psnr_mean",
    } <= set(res)
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert len(saved["per_clip"]["psnr"]) == 3
    assert (tmp_path / "eval" / "samples.png").stat().st_size > 0 and (
        tmp_path / "eval" / "samples.mp4"
    ).stat().st_size > 0
    # resuming with more steps continues from the checkpoint
    cfg.dynamics.train.steps = 4
    again = dyn_trainer.train(cfg, store, run, progress=False)
    assert again["steps_this_run"] == 1


def test_side_by_side_layout():
    h = torch.zeros(2, 2, 1, 3, 8, 8, dtype=torch.uint8)
    p = torch.full((2, 3, 1, 3, 8, 8), 100, dtype=torch.uint8)
    img = dyn_trainer.side_by_side(h, p, p + 1)
    assert img.shape == (2 * 8 + 2, (2 + 3 + 3) * 8 + 4, 3)
    assert img[0, 2 * 8 + 2, 0] == 100 and img[0, -1, 0] == 101 and img[0, 2 * 8, 0] == 255


def test_missing_autoencoder_checkpoint_is_a_clear_error(store, tmp_path):
    cfg = load_config("tiny", OVERRIDES + [f"dynamics.autoencoder_ckpt={tmp_path / 'nope'}"])
    with pytest.raises(InputError, match="autoencoder_ckpt"):
        dyn_trainer.train(cfg, store, tmp_path / "run", progress=False)
