"""Training and evaluation of the dynamics module (``flip-rl train dynamics`` / ``flip-rl eval dynamics``).

train: the autoencoder comes from ``dynamics.autoencoder_ckpt`` (default ``<run_dir>/../autoencoder``,
trained there first when missing); with ``dynamics.cache_latents`` every frame of the store's training
episodes is encoded once (:class:`LatentClipCache`: the store's own clips, their frames as cached
latents; the same batches as encoding ``store.sample``'s pixels), otherwise each sampled batch is encoded. The checkpoint
(``run_dir/ckpt``) holds the DiT and its autoencoder, and its config (dynamics + autoencoder sections,
autoencoder architecture, data shapes), so :func:`load_dynamics_module` needs nothing else.

evaluate: held-out clips (``split="val"``) generated from their history with their ground-truth flows;
PSNR / SSIM (pixels) and latent L2, per clip and averaged, next to the autoencoder's own reconstruction
(the ceiling) and the copy-the-last-frame baseline; writes ``samples.png`` / ``samples.mp4`` (history |
generated | ground truth) and ``metrics.json`` to ``out_dir``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from flip_rl.checkpoint import checkpoint_dir
from flip_rl.config import AutoencoderConfig, DynamicsConfig, FlipConfig
from flip_rl.data.clips import clip_offsets, clip_rows
from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    FUTURE_PIXELS,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PIXELS,
    TASK_INDEX,
)
from flip_rl.data.spec import DataSpec
from flip_rl.errors import InputError
from flip_rl.io import atomic_path, write_text_atomic
from flip_rl.metrics.targets import TargetRecord, above_baseline, at_least_baseline_plus, targets_line
from flip_rl.metrics.video import video_metrics
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import (
    FUTURE_LATENTS,
    HISTORY_LATENTS,
    PRED_FUTURE_LATENTS,
    PRED_FUTURE_PIXELS,
    FlowConditionedVideoDiT,
    build_dynamics_module,
    load_dynamics_module,
)
from flip_rl.modules.pretrained import network_section
from flip_rl.objectives.dynamics import DynamicsLoss
from flip_rl.trainers import autoencoder as ae_trainer
from flip_rl.trainers.distributed import rank_seed
from flip_rl.trainers.trainer import Trainer, module_device, section_device


class LatentClipCache:
    """Every frame of a split's episodes encoded once; draws :meth:`ClipStore.sample`'s clips, as latents.

    The latents (N frames × V × C × h' × w', float32, the autoencoder's deterministic posterior-mean
    encoding, as :class:`DynamicsLoss` encodes pixels) are the only copy held, on ``device`` (default the
    CPU): N·V·C·h'·w'·4 bytes (:attr:`nbytes`). :meth:`sample` draws the current frames with the store's
    own clip sampler (same generator use, same edge padding: frame 0 repeated before the start, the last
    frame after the end), so with equal generator states its batch is ``store.sample``'s with the
    history / future pixels replaced by their latents; flows are read per batch from the store's
    memory-mapped rows, language from its table.
    """

    def __init__(
        self,
        store: Any,
        autoencoder: LatentAutoencoder,
        split: str,
        history: int,
        horizon: int,
        progress: bool = True,
        device: torch.device | str = "cpu",
    ):
        eids = list(store.episode_ids(split))
        if not eids:
            raise InputError(f"clip store has no {split!r} episodes")
        self.sampler = store.sampler(split)
        self.storage = store.storage
        first, last = self.sampler.episode_bounds(self.storage)
        self.history, self.horizon = int(history), int(horizon)
        self.offsets = clip_offsets(self.history, self.horizon)  # h + L row offsets from frame t
        self.slot = torch.full((int(last.max()) + 1,), -1, dtype=torch.long)  # storage row → cache row
        lat, task = [], []
        offset = 0
        ae_device = module_device(autoencoder)
        for eid, a, z in tqdm(
            list(zip(self.sampler.episodes, first.tolist(), last.tolist(), strict=True)),
            desc=f"encode {split} frames",
            disable=not progress,
        ):
            ep = store.episode(eid)  # a checked copy of the episode's rows
            t_len = ep.batch_size[0]
            if t_len != z - a + 1:
                raise InputError(f"episode {eid}: {t_len} rows read, the store's index says {z - a + 1}")
            lat.append(autoencoder.encode_frames(ep.get(PIXELS).to(ae_device)).to(device))
            task.append(ep.get(TASK_INDEX).reshape(t_len))
            self.slot[a : z + 1] = torch.arange(offset, offset + t_len)
            offset += t_len
        self.latents = torch.cat(lat)  # N×V×C×h'×w'
        self.task = torch.cat(task)  # N
        columns = self.storage.get(slice(None))  # memory-mapped views, read per batch
        self.points, self.visible = columns.get(FLOW_POINTS), columns.get(FLOW_VISIBLE)
        self.language_table = torch.as_tensor(store.language_table).float()

    def __len__(self) -> int:
        return self.latents.shape[0]

    @property
    def nbytes(self) -> int:
        """Bytes held by the latents."""
        return self.latents.numel() * self.latents.element_size()

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        """B clips: history latents B×h×V×C×h'×w', future latents B×L×V×C×h'×w', flows, language."""
        current, start, stop = self.sampler.sample_current(self.storage, int(batch_size), generator)
        rows = clip_rows(current, start, stop, self.offsets)  # B×(h+L) storage rows
        lat = self.latents[self.slot[rows].to(self.latents.device)]
        h = self.history
        return TensorDict(
            {
                HISTORY_LATENTS: lat[:, :h],
                FUTURE_LATENTS: lat[:, h:],
                FLOW_POINTS: torch.index_select(self.points.as_subclass(torch.Tensor), 0, current),
                FLOW_VISIBLE: torch.index_select(self.visible.as_subclass(torch.Tensor), 0, current),
                LANGUAGE_EMBEDDING: self.language_table[self.task[self.slot[current]]],
            },
            batch_size=[current.shape[0]],
        )


def checkpoint_config(
    module: FlowConditionedVideoDiT, cfg: DynamicsConfig, acfg: AutoencoderConfig
) -> dict[str, Any]:
    ae = module.autoencoder
    return {
        "dynamics": network_section(cfg),
        "autoencoder": network_section(acfg),
        "autoencoder_architecture": ae.architecture,
        "shapes": module.shape_config(),
    }


def autoencoder_for(cfg: FlipConfig, store: Any, run_dir: Path, progress: bool = True) -> LatentAutoencoder:
    """The dynamics module's autoencoder: loaded from its checkpoint, trained there first if missing."""
    path = (
        Path(cfg.dynamics.autoencoder_ckpt)
        if cfg.dynamics.autoencoder_ckpt
        else run_dir.parent / "autoencoder"
    )
    ckpt = checkpoint_dir(path, "autoencoder checkpoint") if path.exists() else path
    if not (ckpt / "latest").exists() and not (ckpt / "meta.json").exists():
        if cfg.dynamics.autoencoder_ckpt:
            raise InputError(
                f"dynamics.autoencoder_ckpt={cfg.dynamics.autoencoder_ckpt!r}: no checkpoint there"
            )
        print(f"[dynamics] no autoencoder checkpoint at {ckpt}: training one there first")
        ae_trainer.train(cfg, store, path, progress=progress)
        ckpt = path / "ckpt"
    ae = ae_trainer.load_autoencoder(ckpt)
    if ae.kind != cfg.autoencoder.kind:
        raise InputError(f"{ckpt}: autoencoder kind {ae.kind!r}, config says {cfg.autoencoder.kind!r}")
    return ae


def train(
    cfg: FlipConfig, store: Any, run_dir: str | Path, progress: bool = True, resume: bool = True
) -> dict[str, Any]:
    """Train the dynamics module; checkpoints in ``run_dir/ckpt``. Returns the trainer's summary + val metrics."""
    store = ae_trainer.open_store(store, cfg)
    run_dir = Path(run_dir)
    dcfg = cfg.dynamics
    tcfg = dataclasses.replace(dcfg.train, device=section_device(cfg, dcfg.train))
    spec = DataSpec.from_store(store, history=cfg.data.history)
    ae = autoencoder_for(cfg, store, run_dir, progress)
    torch.manual_seed(cfg.seed)
    module = build_dynamics_module(dcfg, ae, dataclasses.asdict(spec))
    loss = DynamicsLoss(module, dcfg)
    gen = torch.Generator().manual_seed(rank_seed(cfg.seed))  # each torchrun rank its own clips
    if dcfg.cache_latents:  # encoded on the training device, kept on the CPU
        ae.to(tcfg.device)
        cache = LatentClipCache(store, ae, "train", spec.history, spec.horizon, progress)
        if progress:
            print(f"[dynamics] latent cache: {len(cache)} frames, {cache.nbytes / 2**20:.1f} MiB")

        def sample_batch(n: int) -> TensorDictBase:
            return cache.sample(n, gen)
    else:

        def sample_batch(n: int) -> TensorDictBase:
            return store.sample(n, split="train", generator=gen)

    val_batch = store.sample(
        min(dcfg.eval_batch, dcfg.eval_clips),
        split="val",
        generator=torch.Generator().manual_seed(cfg.seed + 1),
    )

    def validate(model: FlowConditionedVideoDiT) -> dict[str, float]:
        res = generate_and_score(model, val_batch, dcfg.num_inference_steps, seed=cfg.seed)
        return {k: v for k, v in res.items() if isinstance(v, float)}

    trainer = Trainer(
        "dynamics",
        module,
        loss,
        sample_batch,
        tcfg,
        run_dir,
        config=checkpoint_config(module, dcfg, cfg.autoencoder),
        validate=validate,
        progress=progress,
    )
    summary = trainer.train(resume=resume)
    summary["ckpt"] = str(run_dir / "ckpt")
    summary["variant"] = dcfg.variant
    return summary


@torch.no_grad()
def generate_and_score(
    module: FlowConditionedVideoDiT,
    batch: TensorDictBase,
    num_inference_steps: int,
    seed: int = 0,
    guidance_scale: float = 1.0,
    chunk: int = 8,
    sampler: str | None = None,
) -> dict[str, Any]:
    """Generate the clips of ``batch`` (ground-truth flows) and score them against its future frames.

    Returns per-clip tensors and means: ``psnr``, ``ssim``, ``latent_l2`` of the generated clips;
    ``ae_psnr`` / ``ae_ssim`` of the autoencoder's reconstruction of the ground truth (the ceiling);
    ``copy_psnr`` / ``copy_ssim`` of repeating the last history frame; ``seconds_per_clip`` (wall) and
    ``cpu_seconds_per_clip`` (CPU time of this process) of the generation; and the
    ``pred`` / ``target`` / ``history`` uint8 clips (B×T×V×3×H×W).

    The module runs on its own device (each chunk is moved there); the noise comes from per-clip CPU
    generators (the same samples on any device), and every returned tensor is on the CPU.
    """
    module.eval()
    device = module_device(module)
    g = module.generator
    ae = module.autoencoder
    length = g.horizon
    batch = batch.cpu()
    target = batch.get(FUTURE_PIXELS)[:, :length]
    preds, pred_lat = [], []
    n = batch.batch_size[0]

    def encode(frames: torch.Tensor) -> torch.Tensor:
        return ae.encode_frames(frames.to(device)).cpu()

    t0, c0 = time.perf_counter(), time.process_time()
    for start in range(0, n, chunk):
        sub = (
            batch[start : start + chunk]
            .select(HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING)
            .to(device)
        )
        gens = [torch.Generator().manual_seed(seed + start + i) for i in range(sub.batch_size[0])]
        out = module.generate(
            sub, num_inference_steps, generator=gens, guidance_scale=guidance_scale, sampler=sampler
        )
        preds.append(out.get(PRED_FUTURE_PIXELS).cpu())
        pred_lat.append(out.get(PRED_FUTURE_LATENTS).cpu())
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    pred, pred_latents = torch.cat(preds), torch.cat(pred_lat)
    target_latents = encode(target)
    res: dict[str, Any] = video_metrics(pred, target, pred_latents, target_latents)
    recon = ae.decode_frames(target_latents.to(device)).cpu()
    ceiling = video_metrics(recon, target)
    history = batch.get(HISTORY_PIXELS)
    copy = history[:, -1:].expand_as(target)
    copy_m = video_metrics(copy, target, encode(copy), target_latents)
    for name, m in (("ae", ceiling), ("copy", copy_m)):
        for k, v in m.items():
            res[f"{name}_{k}"] = v
    res["seconds_per_clip"] = seconds / n
    res["cpu_seconds_per_clip"] = cpu_seconds / n
    res.update(pred=pred, target=target, history=history)
    return res


def side_by_side(
    history: torch.Tensor, pred: torch.Tensor, target: torch.Tensor, max_clips: int = 4
) -> np.ndarray:
    """One image: per clip and view a row ``history frames | generated frames | ground-truth frames``.

    Inputs B×T×V×3×H×W uint8 → H'×W'×3 uint8 (2-px white gaps between the three groups).
    """
    rows = []
    for b in range(min(max_clips, pred.shape[0])):
        for v in range(pred.shape[2]):
            groups = [torch.cat(list(x[b, :, v]), dim=-1) for x in (history, pred, target)]
            gap = torch.full((3, groups[0].shape[1], 2), 255, dtype=torch.uint8)
            rows.append(torch.cat([groups[0], gap, groups[1], gap, groups[2]], dim=-1))
            rows.append(torch.full((3, 2, rows[-1].shape[-1]), 255, dtype=torch.uint8))
    return torch.cat(rows[:-1], dim=1).permute(1, 2, 0).numpy()


def write_samples(
    out_dir: Path, history: torch.Tensor, pred: torch.Tensor, target: torch.Tensor, fps: int = 4
) -> list[str]:
    """``samples.png`` (all frames side by side) and ``samples.mp4`` (last history | generated | truth, over time)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / "samples.png"
    with atomic_path(png) as tmp:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(side_by_side(history, pred, target), cv2.COLOR_RGB2BGR))
        tmp.write_bytes(buf.tobytes())
    mp4 = out_dir / "samples.mp4"
    n = min(4, pred.shape[0])
    frames = []
    for i in range(pred.shape[1]):
        rows = []
        for b in range(n):
            for v in range(pred.shape[2]):
                rows.append(torch.cat([history[b, -1, v], pred[b, i, v], target[b, i, v]], dim=-1))
        frames.append(torch.cat(rows, dim=-2).permute(1, 2, 0).numpy())
    tmp = out_dir / ".samples.partial.mp4"  # OpenCV picks the container from the suffix
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
    writer.release()
    os.replace(tmp, mp4)
    return [str(png), str(mp4)]


COPY_LAST_PSNR_MARGIN_DB = 1.5  # target: PSNR ≥ copy-last + 1.5 dB


def dynamics_targets(summary: dict[str, Any]) -> list[TargetRecord]:
    """The dynamics module's targets from :func:`generate_and_score`'s means: PSNR ≥ copy-last + 1.5 dB,
    SSIM > copy-last's."""
    return [
        at_least_baseline_plus(
            "PSNR",
            summary["psnr_mean"],
            "copy-last",
            summary["copy_psnr_mean"],
            COPY_LAST_PSNR_MARGIN_DB,
            " dB",
        ),
        above_baseline("SSIM", summary["ssim_mean"], "copy-last", summary["copy_ssim_mean"]),
    ]


def evaluate(
    cfg: FlipConfig,
    store: Any,
    ckpt: str | Path,
    out_dir: str | Path | None = None,
    num_inference_steps: int | None = None,
) -> dict[str, Any]:
    """Evaluate a dynamics checkpoint on ``cfg.dynamics.eval_clips`` held-out clips with ground-truth flows.

    Steps / guidance from ``cfg.dynamics`` (``num_inference_steps`` overrides). Returns the mean metrics
    (floats) and the ``targets`` (:func:`dynamics_targets`, printed as one line) and, when ``out_dir`` is
    given, writes ``metrics.json`` (with per-clip values) and samples.
    """
    store = ae_trainer.open_store(store, cfg)
    dcfg = cfg.dynamics
    module = load_dynamics_module(ckpt, section_device(cfg, dcfg.train))
    steps = dcfg.num_inference_steps if num_inference_steps is None else num_inference_steps
    batch = store.sample(dcfg.eval_clips, split="val", generator=torch.Generator().manual_seed(cfg.seed + 1))
    res = generate_and_score(
        module, batch, steps, seed=cfg.seed, guidance_scale=dcfg.guidance_scale, chunk=dcfg.eval_batch
    )
    summary: dict[str, Any] = {k: v for k, v in res.items() if isinstance(v, float)}
    summary.update(
        {
            "clips": batch.batch_size[0],
            "num_inference_steps": steps,
            "variant": module.generator.cfg.variant,
            "ckpt": str(ckpt),
        }
    )
    summary["targets"] = dynamics_targets(summary)
    print(targets_line("dynamics", summary["targets"]))
    if out_dir is not None:
        out = Path(out_dir)
        summary["files"] = write_samples(out, res["history"], res["pred"], res["target"])
        per_clip = {k: v.tolist() for k, v in res.items() if isinstance(v, torch.Tensor) and v.dim() == 1}
        write_text_atomic(out / "metrics.json", json.dumps({**summary, "per_clip": per_clip}, indent=2))
    return summary
