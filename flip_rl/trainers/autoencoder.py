"""Training of the latent autoencoder on the clip store's frames (``flip-rl train autoencoder``).

``kl``: trains the small AutoencoderKL (MSE + β·KL) with :class:`flip_rl.trainers.Trainer`, then
estimates the latent shift/scale (unit variance) on training frames and saves them in the checkpoint.
``pretrained`` / ``pixel``: nothing to train; only the shift/scale are estimated and a checkpoint written
(so the dynamics module always starts from ``<run_dir>/ckpt``).

Checkpoint config: ``{"autoencoder": <section without train>, "image_size": H, "architecture": <diffusers
AutoencoderKL config dict>}``; :func:`load_autoencoder` rebuilds from it and loads the EMA weights.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import torch
from tensordict import TensorDict

from flip_rl.checkpoint import CheckpointManager
from flip_rl.config import AutoencoderConfig, FlipConfig
from flip_rl.data.schema import FUTURE_PIXELS, HISTORY_PIXELS
from flip_rl.data.spec import DataSpec
from flip_rl.data.store import ClipStore
from flip_rl.errors import InputError
from flip_rl.io import atomic_path, write_text_atomic
from flip_rl.metrics.video import psnr, ssim
from flip_rl.modules.autoencoder import LatentAutoencoder, load_autoencoder, to_uint8
from flip_rl.modules.pretrained import network_section
from flip_rl.objectives.autoencoder import FRAMES, AutoencoderLoss
from flip_rl.trainers.distributed import rank_seed
from flip_rl.trainers.trainer import Trainer, module_device, section_device


def open_store(store: Any, cfg: FlipConfig) -> Any:
    """A ClipStore from a path (opened for this config's history / flow horizon), or the store as given."""
    if store is None:
        raise InputError("--store: this command needs a clip store (held-out clips / training frames)")
    if isinstance(store, str | Path):
        path = Path(store)
        if not path.exists():
            raise InputError(f"--store {path}: no such clip store")
        return ClipStore.open(
            path,
            history=cfg.data.history,
            future=cfg.annotate.horizon,
            action_horizon=cfg.policy.action_horizon,
        )
    return store


def sample_frames(
    store: Any, n: int, split: str = "train", generator: torch.Generator | None = None
) -> torch.Tensor:
    """``n`` random frames N×3×H×W uint8 drawn from the history and future frames of sampled clips."""
    clips = store.sample(max(1, (n + 3) // 4), split=split, generator=generator)
    frames = torch.cat([clips.get(HISTORY_PIXELS), clips.get(FUTURE_PIXELS)], dim=1).flatten(0, 2)
    idx = torch.randperm(frames.shape[0], generator=generator)[:n]
    if idx.numel() < n:
        idx = idx.repeat((n + idx.numel() - 1) // idx.numel())[:n]
    return frames[idx]


def on_device_batches(model: LatentAutoencoder, batches: Iterable[torch.Tensor]) -> Iterator[torch.Tensor]:
    """The frame batches, each moved to ``model``'s device (for :meth:`LatentAutoencoder.fit_scale`)."""
    device = module_device(model)
    for frames in batches:
        yield frames.to(device)


@torch.no_grad()
def reconstruct(model: LatentAutoencoder, frames: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """uint8 reconstructions (CPU) of CPU uint8 frames N×3×H×W, encoded on ``model``'s device in chunks."""
    device = module_device(model)
    return torch.cat([to_uint8(model.decode(model.encode(f.to(device)))).cpu() for f in frames.split(chunk)])


def checkpoint_config(ae: LatentAutoencoder, cfg: AutoencoderConfig) -> dict[str, Any]:
    section = network_section(cfg)
    return {"autoencoder": section, "image_size": ae.image_size, "architecture": ae.architecture}


def train(cfg: FlipConfig, store: Any, run_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Train (``kl``) or prepare (``pretrained``/``pixel``) the autoencoder; checkpoint in ``run_dir/ckpt``.

    Returns a summary: steps, seconds, the latent shift/scale, and the reconstruction PSNR (dB, uint8
    frames) of held-out frames (``val_psnr``).
    """
    store = open_store(store, cfg)
    acfg = cfg.autoencoder
    tcfg = dataclasses.replace(acfg.train, device=section_device(cfg, acfg.train))
    ae = LatentAutoencoder(acfg, DataSpec.from_store(store, history=cfg.data.history).image_size)
    run_dir = Path(run_dir)
    gen = torch.Generator().manual_seed(rank_seed(cfg.seed))  # each torchrun rank its own frames
    summary: dict[str, Any] = {"name": "autoencoder", "kind": acfg.kind}

    def validate(model: LatentAutoencoder) -> dict[str, float]:
        vgen = torch.Generator().manual_seed(cfg.seed + 1)
        frames = torch.cat(
            [sample_frames(store, acfg.train.batch_size, "val", vgen) for _ in range(acfg.val_batches)]
        )
        recon = reconstruct(model, frames)
        return {"psnr": float(psnr(recon[:, None], frames[:, None]).mean())}

    if acfg.kind == "kl":
        loss = AutoencoderLoss(ae, acfg.kl_weight)
        trainer = Trainer(
            "autoencoder",
            ae,
            loss,
            lambda n: TensorDict({FRAMES: sample_frames(store, n, "train", gen)}, batch_size=[n]),
            tcfg,
            run_dir,
            config=checkpoint_config(ae, acfg),
            validate=validate,
            progress=progress,
        )
        result = trainer.train()
        summary.update(
            {k: result[k] for k in ("steps", "steps_this_run", "seconds", "first_loss", "last_loss")}
        )
        model = trainer.ema.module
        model.eval()
        shift, scale = model.fit_scale(
            on_device_batches(
                model,
                (
                    sample_frames(store, acfg.train.batch_size, "train", gen)
                    for _ in range(acfg.scale_batches)
                ),
            )
        )
        ae.shift.fill_(shift)
        ae.scale.fill_(scale)
        trainer.save()
        summary["val_psnr"] = result["val"].get("psnr")
    else:
        ae.to(tcfg.device).eval()
        shift, scale = ae.fit_scale(
            on_device_batches(
                ae,
                (
                    sample_frames(store, acfg.train.batch_size, "train", gen)
                    for _ in range(acfg.scale_batches)
                ),
            )
        )
        CheckpointManager(run_dir / "ckpt", config=checkpoint_config(ae, acfg)).save(
            0, {"model": ae, "ema": ae}, extra={"name": "autoencoder"}
        )
        summary["val_psnr"] = validate(ae)["psnr"]
    summary.update({"shift": shift, "scale": scale, "ckpt": str(run_dir / "ckpt")})
    return summary


def evaluate(
    cfg: FlipConfig, store: Any, ckpt: str | Path, out_dir: str | Path | None = None, frames: int = 64
) -> dict[str, Any]:
    """Reconstruction PSNR / SSIM (uint8 frames) of ``frames`` held-out frames; ``out_dir``: a PNG (top:
    originals, bottom: reconstructions) and ``metrics.json``."""
    store = open_store(store, cfg)
    ae = load_autoencoder(ckpt, section_device(cfg, cfg.autoencoder.train))
    x = sample_frames(store, frames, "val", torch.Generator().manual_seed(cfg.seed + 1))
    recon = ae.decode_frames(ae.encode_frames(x.to(module_device(ae)))).cpu()
    out: dict[str, Any] = {
        "kind": ae.kind,
        "frames": frames,
        "psnr": float(psnr(recon[:, None], x[:, None]).mean()),
        "ssim": float(ssim(recon[:, None], x[:, None]).mean()),
        "latent_shape": list(ae.latent_shape(ae.image_size)),
        "shift": float(ae.shift),
        "scale": float(ae.scale),
        "ckpt": str(ckpt),
    }
    if out_dir is not None:
        out_path = Path(out_dir)
        out_path.mkdir(parents=True, exist_ok=True)
        n = min(8, frames)
        grid = torch.cat([torch.cat(list(x[:n]), dim=-1), torch.cat(list(recon[:n]), dim=-1)], dim=-2)
        with atomic_path(out_path / "reconstructions.png") as tmp:
            ok, buf = cv2.imencode(".png", cv2.cvtColor(grid.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
            tmp.write_bytes(buf.tobytes())
        write_text_atomic(out_path / "metrics.json", json.dumps(out, indent=2))
        out["files"] = [str(out_path / "reconstructions.png"), str(out_path / "metrics.json")]
    return out
