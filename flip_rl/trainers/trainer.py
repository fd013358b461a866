"""One training loop for every module: AdamW, EMA, grad clipping, checkpoints, TorchRL logger, resume.

Under ``torchrun`` the loss module is wrapped in DistributedDataParallel (gloo on CPU, nccl on GPU):
each rank draws ``batch_size // world_size`` samples itself (a sampler that takes a second argument is
called as ``sample_batch(n, rank)``; samplers with their own generator seed it with
:func:`~flip_rl.trainers.distributed.rank_seed`), gradients are averaged, and only rank 0 logs, validates
and writes checkpoints.

The loop is deliberately explicit (as TorchRL's sota recipes): sample a batch, call the LossModule,
sum its ``loss_*`` terms, step, update the EMA, log, validate, checkpoint. A non-finite loss term stops
training with an error naming the step and the term; the last good checkpoint stays on disk.

Devices: the model, loss module and EMA live on ``cfg.device``; every batch is moved there (pinned and
non-blocking on CUDA), and ``validate`` receives the EMA model on that device, so it must move its own
inputs (see :func:`module_device`). On CUDA, float32 matmuls use TF32 unless ``cfg.tf32`` is off;
``cfg.amp_dtype`` picks bf16 or fp16 autocast (fp16 with a gradient scaler).
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from flip_rl.checkpoint import CheckpointManager, config_mismatches
from flip_rl.config import TrainConfig
from flip_rl.errors import InputError
from flip_rl.trainers.distributed import barrier, init_distributed


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN or infinite."""


AMP_DTYPES: dict[str, torch.dtype | None] = {
    "": None,
    "none": None,
    "fp32": None,
    "float32": None,
    "bf16": torch.bfloat16,
    "bfloat16": torch.bfloat16,
    "fp16": torch.float16,
    "float16": torch.float16,
}


def resolve_amp_dtype(name: str | None) -> torch.dtype | None:
    """The autocast dtype of an ``amp_dtype`` setting (None: no autocast); an unknown name is an error."""
    key = "none" if name is None else str(name).strip().lower()
    if key not in AMP_DTYPES:
        raise ValueError(f"amp_dtype={name!r}: expected one of none, bf16, bfloat16, fp16, float16, fp32")
    return AMP_DTYPES[key]


def section_device(cfg: Any, tcfg: TrainConfig) -> str:
    """The device of a module section: its ``train.device``, or the run's ``device`` when the section
    leaves it at ``cpu`` (so ``device=cuda`` moves every module)."""
    top = str(getattr(cfg, "device", "cpu") or "cpu")
    own = str(tcfg.device or "cpu")
    return top if own == "cpu" and top != "cpu" else own


def module_device(module: nn.Module) -> torch.device:
    """The device of a module's first parameter (or buffer); CPU for a module with neither."""
    for t in module.parameters():
        return t.device
    for t in module.buffers():
        return t.device
    return torch.device("cpu")


def enable_tf32(device: torch.device) -> None:
    """TF32 for float32 matmuls and cuDNN convolutions on CUDA (a no-op elsewhere).

    Through the legacy flags only: once the newer ``fp32_precision`` settings are mixed in, reading
    ``torch.get_float32_matmul_precision()`` (as inductor does) raises.
    """
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")
        torch.backends.cudnn.allow_tf32 = True


def to_device(batch: TensorDictBase, device: torch.device) -> TensorDictBase:
    """``batch`` on ``device``: pinned and non-blocking from CPU to CUDA, a plain ``.to`` otherwise."""
    if device.type == "cuda" and batch.device != device:
        if batch.device is None or batch.device.type == "cpu":
            with contextlib.suppress(RuntimeError):  # pinning can fail (no CUDA host memory)
                batch = batch.pin_memory()
        return batch.to(device, non_blocking=True)
    return batch.to(device)


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of the ``loss_*`` entries of a LossModule's output."""
    terms = [v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss_")]
    if not terms:
        raise ValueError(f"loss module returned no 'loss_*' terms (keys: {list(losses.keys())})")
    return sum(t.sum() for t in terms)


def check_finite(losses: TensorDictBase, step: int, ckpt_hint: str) -> None:
    """Raise :class:`NonFiniteLossError` naming the first non-finite ``loss_*`` term."""
    for k, v in losses.items():
        if isinstance(k, str) and k.startswith("loss_") and not torch.isfinite(v).all():
            raise NonFiniteLossError(
                f"step {step}: loss term {k!r} is {v.detach().float().mean().item()}; training stopped. "
                f"Last good checkpoint: {ckpt_hint}"
            )


LR_SCHEDULES = ("constant", "cosine")


class Trainer:
    """Trains ``model`` by minimising ``loss_module(batch)``, batches from ``sample_batch(batch_size)``.

    Args:
        name: short name of the module (log and checkpoint sub-directory).
        model: the network to optimise, average (EMA) and checkpoint.
        loss_module: a TorchRL ``LossModule`` (or any nn.Module) mapping a batch to ``loss_*`` terms.
        sample_batch: callable ``(batch_size)`` returning a TensorDict batch; under torchrun ``(batch_size, rank)``.
        cfg: :class:`TrainConfig`.
        run_dir: checkpoints go to ``run_dir/ckpt``, logs to ``run_dir/logs``.
        config: the module's architecture config (saved with checkpoints, checked on resume).
        validate: optional callable(ema_model) → dict of metrics, run every ``val_every`` steps and at the end.
    """

    def __init__(
        self,
        name: str,
        model: nn.Module,
        loss_module: nn.Module,
        sample_batch: Callable[[int], TensorDictBase],
        cfg: TrainConfig,
        run_dir: str | Path,
        config: Mapping[str, Any] | None = None,
        validate: Callable[[nn.Module], Mapping[str, float]] | None = None,
        progress: bool = True,
    ):
        self.name = name
        self.cfg = cfg
        self.rank, self.world_size, self.device = init_distributed(cfg.device)
        if cfg.batch_size % self.world_size:
            raise ValueError(
                f"batch_size={cfg.batch_size} must be divisible by the number of processes ({self.world_size})"
            )
        self.local_batch_size = cfg.batch_size // self.world_size
        if cfg.lr_schedule not in LR_SCHEDULES:
            raise InputError(f"train.lr_schedule={cfg.lr_schedule!r}; expected one of {list(LR_SCHEDULES)}")
        self.amp_dtype = resolve_amp_dtype(cfg.amp_dtype)
        if cfg.tf32:
            enable_tf32(self.device)
        self.model = model.to(self.device)
        self.loss_module = loss_module.to(self.device)
        self.sample_batch = sample_batch
        self.validate = validate
        self.progress = progress and self.rank == 0
        self.run_dir = Path(run_dir)
        params = [p for p in self.loss_module.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=cfg.betas)
        self.ema = AveragedModel(
            self.model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True
        )
        # fp16 needs loss scaling; bf16 and fp32 do not (a disabled scaler is a pass-through)
        scaled = self.amp_dtype is torch.float16 and self.device.type in ("cuda", "cpu")
        self.scaler = torch.amp.GradScaler("cuda" if self.device.type == "cuda" else "cpu", enabled=scaled)
        self.ckpt = CheckpointManager(
            self.run_dir / "ckpt", config=dict(config or {}), keep=cfg.keep_checkpoints
        )
        self.step = 0
        self.resume_changes: list[str] = []  # loss / train / eval settings that differ from the resumed ones
        self.logger = None
        if cfg.logger and self.rank == 0:
            self.logger = get_logger(cfg.logger, logger_name=str(self.run_dir / "logs"), experiment_name=name)
        self._loss_fn = self.loss_module
        if self.world_size > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self._loss_fn = DistributedDataParallel(self.loss_module, device_ids=ids)
        if cfg.compile:
            self._loss_fn = torch.compile(self._loss_fn, backend=cfg.compile_backend)

    # -- checkpoints -------------------------------------------------------------------------------
    def _objects(self) -> dict[str, nn.Module]:
        return {"model": self.model, "ema": self.ema.module}

    def _optimizers(self) -> dict[str, Any]:
        out: dict[str, Any] = {"optim": self.optimizer}
        if self.scaler.is_enabled():
            out["grad_scaler"] = self.scaler
        return out

    def save(self) -> Path | None:
        """Write a checkpoint (rank 0 only; the other ranks wait for it).

        The EMA's update count (``ema_n_averaged``) goes into the checkpoint's ``extra``: without it a
        resumed EMA would restart from the current weights at its first update.
        """
        path = None
        if self.rank == 0:
            extra = {"name": self.name, "ema_n_averaged": int(self.ema.n_averaged)}
            path = self.ckpt.save(self.step, self._objects(), self._optimizers(), extra=extra)
        barrier()
        return path

    def resume(self) -> bool:
        """Load the latest checkpoint in ``run_dir/ckpt`` if any; returns whether one was loaded.

        The checkpoint's config record must match ``config`` in its ``net`` fields (:func:`net_record`): a
        changed width is a :class:`CheckpointError` naming the field. Changed ``loss`` / ``train`` / ``eval``
        settings are allowed; they are listed in :attr:`resume_changes` (and the summary's
        ``resume_changes``), and the checkpoints written from here on record the new values."""
        if self.rank == 0:
            self.ckpt.clean_incomplete()
        latest = self.ckpt.latest()
        if latest is None:
            return False
        # the manager compares the net fields (its net_view) before it loads anything
        meta = self.ckpt.load(self._objects(), self._optimizers(), path=latest, map_location=self.device)
        self.resume_changes = config_mismatches(meta.get("config", {}), self.ckpt.config)
        if self.resume_changes and self.progress:
            print(f"[{self.name}] resuming {latest} with changed settings: " + "; ".join(self.resume_changes))
        self.step = int(meta["step"])
        # checkpoints written before the count was saved: the EMA had one update per step
        n_averaged = int(meta.get("extra", {}).get("ema_n_averaged", self.step))
        self.ema.n_averaged.fill_(n_averaged)
        return True

    # -- loop --------------------------------------------------------------------------------------
    def _sample(self) -> TensorDictBase:
        if self.world_size > 1 and _takes_rank(self.sample_batch):
            return self.sample_batch(self.local_batch_size, self.rank)
        return self.sample_batch(self.local_batch_size)  # (rank-seeded: the global RNG, see train())

    def _lr(self) -> float:
        warmup = int(self.cfg.warmup_steps)
        if warmup and self.step < warmup:
            return self.cfg.lr * (self.step + 1) / warmup
        if self.cfg.lr_schedule == "cosine":
            span = max(1, int(self.cfg.steps) - warmup)
            progress = min(1.0, (self.step - warmup) / span)
            return self.cfg.lr * 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.cfg.lr

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.amp_dtype is not None:
            return torch.autocast(self.device.type, dtype=self.amp_dtype)
        return contextlib.nullcontext()

    def train_step(self, batch: TensorDictBase) -> dict[str, float]:
        """One optimisation step on ``batch`` (moved to the trainer's device); returns its scalar metrics."""
        self.loss_module.train()
        for group in self.optimizer.param_groups:
            group["lr"] = self._lr()
        with self._autocast():
            losses = self._loss_fn(to_device(batch, self.device))
        loss = total_loss(losses)
        # every scalar of the step in one device-to-host copy (one sync), checked before the update
        names = [k for k, v in losses.items() if isinstance(v, torch.Tensor) and v.numel() > 0]
        scalars = [losses.get(k).detach().float().mean() for k in names] + [loss.detach().float()]
        values = torch.stack([v.to(self.device) for v in scalars]).tolist()  # a term may be a CPU constant
        if not all(math.isfinite(v) for v in values):
            last = self.ckpt.latest()
            check_finite(losses, self.step, str(last) if last else "none yet")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for g in self.optimizer.param_groups for p in g["params"]], self.cfg.grad_clip or float("inf")
        )
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.ema.update_parameters(self.model)
        out = dict(zip(names, values[:-1], strict=True))
        out["loss"] = values[-1]
        out["grad_norm"] = float(grad_norm)
        return out

    def log(self, metrics: Mapping[str, float], prefix: str = "train") -> None:
        if self.logger is None:
            return
        for k, v in metrics.items():
            self.logger.log_scalar(f"{prefix}/{k}", float(v), step=self.step)

    def run_validation(self) -> dict[str, float]:
        if self.validate is None or self.rank != 0:
            return {}
        self.ema.module.eval()
        with torch.no_grad():
            metrics = dict(self.validate(self.ema.module))
        self.log(metrics, prefix="val")
        return metrics

    def train(self, resume: bool = True) -> dict[str, Any]:
        """Run to ``cfg.steps`` (continuing from the latest checkpoint when ``resume``); returns a summary."""
        if resume:
            self.resume()
        torch.manual_seed(self.cfg.seed + self.step + 1000 * self.rank)
        start_step, t0 = self.step, time.perf_counter()
        history: list[dict[str, float]] = []
        bar = tqdm(
            total=self.cfg.steps, initial=self.step, desc=f"train {self.name}", disable=not self.progress
        )
        val: dict[str, float] = {}
        while self.step < self.cfg.steps:
            batch = self._sample()
            metrics = self.train_step(batch)
            self.step += 1
            history.append(metrics)
            bar.update(1)
            if self.step % self.cfg.log_every == 0 or self.step == self.cfg.steps:
                self.log(metrics)
                bar.set_postfix(loss=f"{metrics['loss']:.4f}")
            if self.cfg.val_every and self.step % self.cfg.val_every == 0 and self.step < self.cfg.steps:
                val = self.run_validation()
            if self.step % self.cfg.ckpt_every == 0 and self.step < self.cfg.steps:
                self.save()
        bar.close()
        if self.step > start_step or self.ckpt.latest() is None:
            self.save()
        val = self.run_validation() or val
        return {
            "name": self.name,
            "steps": self.step,
            "steps_this_run": self.step - start_step,
            "seconds": time.perf_counter() - t0,
            "first_loss": history[0]["loss"] if history else None,
            "last_loss": history[-1]["loss"] if history else None,
            "history": history,
            "val": val,
            "resume_changes": list(self.resume_changes),
            "config": dataclasses.asdict(self.cfg),
        }


def _takes_rank(sample_batch: Callable[..., Any]) -> bool:
    """Whether ``sample_batch`` can be called as ``(batch_size, rank)``."""
    try:
        inspect.signature(sample_batch).bind(1, 0)
    except TypeError:
        return False
    except ValueError:  # no signature (a builtin): assume the documented two-argument form
        return True
    return True
