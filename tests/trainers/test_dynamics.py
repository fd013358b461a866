import json

import pytest
import torch

from flip_rl.config import load_config
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE, FUTURE_PIXELS, HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.errors import InputError
from flip_rl.modules.dynamics import FUTURE_LATENTS, HISTORY_LATENTS, PRED_FUTURE_PIXELS
from flip_rl.objectives.dynamics import DynamicsLoss
from flip_rl.testing.stores import write_synthetic_store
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


def _kl_autoencoder(cfg):
    from flip_rl.modules.autoencoder import LatentAutoencoder

    torch.manual_seed(0)
    ae = LatentAutoencoder(cfg.autoencoder, 32)
    ae.shift.fill_(0.1)
    ae.scale.fill_(2.0)
    return ae.eval()


def test_latent_cache_matches_the_store_layout(store):
    cfg = load_config("tiny", OVERRIDES + ["autoencoder.kind=pixel"])
    from flip_rl.modules.autoencoder import LatentAutoencoder

    ae = LatentAutoencoder(cfg.autoencoder, 32)
    cache = dyn_trainer.LatentClipCache(store, ae, "train", history=2, horizon=4, progress=False)
    assert len(cache) == store.num_frames("train")
    assert cache.nbytes == len(cache) * 2 * 3 * 32 * 32 * 4  # frames × V × C × h' × w' × float32
    b = cache.sample(5, torch.Generator().manual_seed(0))
    assert b[HISTORY_LATENTS].shape == (5, 2, 2, 3, 32, 32)
    assert b[FUTURE_LATENTS].shape == (5, 4, 2, 3, 32, 32)
    # first frame of the first episode: history padded with frame 0, future = frames 1..4
    eid = store.episode_ids("train")[0]
    ep = store.episode(eid)
    lat = ae.encode_frames(ep["obs", "pixels"][:5])
    first = int(cache.sampler.episode_bounds(cache.storage)[0][0])
    rows = dyn_trainer.clip_rows(
        torch.tensor([first]), torch.tensor([first]), torch.tensor([first + 9]), cache.offsets
    )
    assert torch.equal(cache.latents[cache.slot[rows]][0], lat[[0, 0, 1, 2, 3, 4]])
    assert torch.equal(cache.points[first], ep["flow", "points"][0])


def test_cached_batches_equal_the_store_batches_encoded_on_the_fly(store):
    """Same generator state → the store's clips, with latents equal to encoding their pixels each step."""
    cfg = load_config("tiny", OVERRIDES)
    ae = _kl_autoencoder(cfg)
    cache = dyn_trainer.LatentClipCache(store, ae, "train", history=2, horizon=4, progress=False)
    g_cache, g_store = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    padded = 0
    for _ in range(3):  # the generators stay in step
        cached = cache.sample(32, g_cache)
        raw = store.sample(32, split="train", generator=g_store)
        padded += int((~raw["history", "valid"]).sum())
        hist = ae.encode_frames(raw[HISTORY_PIXELS])
        fut = ae.encode_frames(raw[FUTURE_PIXELS][:, :4])
        assert torch.allclose(cached[HISTORY_LATENTS], hist, atol=1e-5, rtol=1e-5)
        assert torch.allclose(cached[FUTURE_LATENTS], fut, atol=1e-5, rtol=1e-5)
        for key in (FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING):
            assert torch.equal(cached[key], raw[key]), key
    assert padded > 0  # clips at an episode's start were among them


def test_cached_and_on_the_fly_batches_give_the_same_loss_and_gradients(store):
    cfg = load_config("tiny", OVERRIDES)
    ae = _kl_autoencoder(cfg)
    shapes = {"image_size": 32, "views": 2, "history": 2, "horizon": 4, "embedding_dim": 16}
    module = dyn_trainer.build_dynamics_module(cfg.dynamics, ae, shapes)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "ada" in name or "final.linear" in name or "cross_gate" in name:
                p.add_(torch.randn(p.shape) * 0.05)
    loss = DynamicsLoss(module, cfg.dynamics)
    cache = dyn_trainer.LatentClipCache(store, ae, "train", history=2, horizon=4, progress=False)
    results = []
    for batch in (
        cache.sample(6, torch.Generator().manual_seed(5)),
        store.sample(6, split="train", generator=torch.Generator().manual_seed(5)),
    ):
        torch.manual_seed(11)  # same timesteps, noise and condition drops
        module.zero_grad()
        out = loss(batch)
        out["loss_diffusion"].backward()
        grads = [p.grad.clone() for p in module.parameters() if p.grad is not None]
        results.append((out["loss_diffusion"].detach(), grads))
    (a, ga), (b, gb) = results
    assert torch.allclose(a, b, atol=1e-6, rtol=1e-5) and len(ga) == len(gb) > 0
    assert all(torch.allclose(x, y, atol=1e-6, rtol=1e-4) for x, y in zip(ga, gb, strict=True))


def test_train_load_and_evaluate_dynamics(store, tmp_path, capsys):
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
    psnr, ssim = res["targets"]
    assert (psnr["baseline"], ssim["baseline"]) == (res["copy_psnr_mean"], res["copy_ssim_mean"])
    assert (
        psnr["met"] == (res["psnr_mean"] >= res["copy_psnr_mean"] + 1.5)
        and saved["targets"] == res["targets"]
    )
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("dynamics: PSNR "))
    assert "vs copy-last" in line and " | SSIM " in line
    from flip_rl import cli

    assert (
        cli.main(["eval", "dynamics", "--store", str(store.path), "--ckpt", str(run / "ckpt"), *OVERRIDES])
        == 0
    )
    assert line in capsys.readouterr().out.splitlines()  # the same line from `flip-rl eval dynamics`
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


def test_a_flow_warp_model_trains_loads_and_resumes_only_with_its_warp(store, tmp_path):
    from flip_rl.trainers.checkpoint import CheckpointError

    cfg = load_config("tiny", OVERRIDES + ["dynamics.flow_warp=residual"])
    run = tmp_path / "run" / "dynamics"
    out = dyn_trainer.train(cfg, store, run, progress=False)
    assert out["steps"] == 3 and "psnr_mean" in out["val"]
    module = dyn_trainer.load_dynamics_module(run)
    assert module.generator.cfg.flow_warp == "residual" and module.denoiser.patch.proj.in_channels == 8
    td = module.generate(store.sample(2, split="val"), 2)
    assert td[PRED_FUTURE_PIXELS].shape == (2, 4, 2, 3, 32, 32)
    cfg = load_config("tiny", OVERRIDES + ["dynamics.train.steps=4"])  # flow_warp=none: another network
    with pytest.raises(CheckpointError, match="flow_warp"):
        dyn_trainer.train(cfg, store, run, progress=False)
