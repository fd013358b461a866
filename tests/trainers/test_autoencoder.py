import pytest
import torch

from flip_rl.config import load_config
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers import autoencoder as ae_trainer

from .test_dynamics import OVERRIDES


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    torch.set_num_threads(1)
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s", image_size=32, views=2, grid=4, horizon=4, history=2, future=4
    )


def test_autoencoder_train_then_load(store, tmp_path):
    cfg = load_config("tiny", OVERRIDES)
    out = ae_trainer.train(cfg, store, tmp_path / "autoencoder", progress=False)
    assert out["steps"] == 4 and out["val_psnr"] is not None
    ae = ae_trainer.load_autoencoder(tmp_path / "autoencoder")
    assert abs(ae.scale.item() - out["scale"]) < 1e-6 and ae.scale.item() != 1.0
    frames = ae_trainer.sample_frames(store, 8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        z = ae.encode(frames)
    assert z.shape == (8, 4, 16, 16) and 0.3 < float(z.std()) < 3.0  # unit-variance scaling, on other frames


def test_pixel_autoencoder_needs_no_training(store, tmp_path):
    cfg = load_config("tiny", OVERRIDES + ["autoencoder.kind=pixel"])
    out = ae_trainer.train(cfg, store, tmp_path / "ae", progress=False)
    assert "steps" not in out
    ae = ae_trainer.load_autoencoder(tmp_path / "ae")
    assert ae.kind == "pixel" and ae.latent_shape(32) == (3, 32, 32)


def test_sample_frames_draws_from_history_and_future(store):
    f = ae_trainer.sample_frames(store, 10, generator=torch.Generator().manual_seed(0))
    assert f.shape == (10, 3, 32, 32) and f.dtype == torch.uint8


def test_evaluate_writes_reconstructions(store, tmp_path):
    cfg = load_config("tiny", OVERRIDES + ["autoencoder.kind=pixel"])
    ae_trainer.train(cfg, store, tmp_path / "ae", progress=False)
    out = ae_trainer.evaluate(cfg, store, tmp_path / "ae" / "ckpt", out_dir=tmp_path / "eval", frames=8)
    assert out["psnr"] > 40 and out["ssim"] > 0.99  # pixel kind: exact up to uint8 rounding
    assert (tmp_path / "eval" / "reconstructions.png").stat().st_size > 0


def test_no_store_is_a_clear_error(tmp_path):
    import pytest as _pytest

    from flip_rl.errors import InputError

    with _pytest.raises(InputError, match="--store"):
        ae_trainer.train(load_config("tiny", OVERRIDES), None, tmp_path)
