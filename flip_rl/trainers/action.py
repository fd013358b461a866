"""Training and evaluation of the action module (``flip-rl train action`` / ``flip-rl eval action``).

    result = train(cfg, store, run_dir)            # checkpoints in run_dir/ckpt (EMA kept), CSV logs
    metrics = evaluate(cfg, store, run_dir)        # ADE / LTDR on held-out episodes, printed
    module = load_action_module(run_dir)           # the EMA module, rebuilt from the checkpoint's config

``cfg`` is a :class:`~flip_rl.config.FlipConfig` (its ``action`` section is used); ``store`` is a ClipStore,
any object with ``.sample(batch_size, split, generator=None)`` and ``.meta``, or the path of a store.
Validation samples fixed batches from the ``val`` split (held-out episodes) and draws z from the prior.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from flip_rl.config import ActionConfig
from flip_rl.data.schema import FLOW_POINTS, FLOW_VISIBLE, HISTORY_PIXELS
from flip_rl.data.spec import DataSpec
from flip_rl.data.store import open_store
from flip_rl.errors import InputError
from flip_rl.io import write_text_atomic
from flip_rl.metrics.flow import best_of_n_metrics, flow_metrics, mean_sample_metrics, static_metrics
from flip_rl.metrics.targets import TargetRecord, at_most_times_baseline, targets_line
from flip_rl.modules.action import ActionShapes, load_action_module, make_action_module
from flip_rl.modules.pretrained import network_section
from flip_rl.objectives.action import make_action_loss
from flip_rl.trainers.trainer import Trainer, module_device, section_device
from flip_rl.viz.flows import flow_comparison
from flip_rl.viz.media import write_png

NAME = "action"


def action_shapes(spec: DataSpec) -> ActionShapes:
    """The action module's data shapes (h, L, V, E, H) of a store's :class:`~flip_rl.data.spec.DataSpec`."""
    return ActionShapes(spec.history, spec.horizon, spec.views, spec.embedding_dim, spec.image_size)


def _arch_config(acfg: ActionConfig, shapes: ActionShapes) -> dict[str, Any]:
    """What a checkpoint needs to rebuild the module (training settings excluded, so resuming may extend)."""
    arch = network_section(acfg)
    return {"action": arch, "shapes": dataclasses.asdict(shapes)}


def validation_batches(
    store: Any, acfg: ActionConfig, split: str = "val", seed: int = 0
) -> list[TensorDictBase]:
    """``acfg.val_batches`` fixed batches of held-out samples (the same ones at every validation)."""
    g = torch.Generator().manual_seed(seed)
    return [
        store.sample(acfg.train.batch_size, split=split, generator=g) for _ in range(max(1, acfg.val_batches))
    ]


@torch.no_grad()
def evaluate_module(
    module: nn.Module,
    batches: list[TensorDictBase],
    num_samples: int = 1,
    threshold_px: float = 1.0,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> dict[str, float]:
    """Flow metrics of prior samples over ``batches``: one sample each, plus oracle best-of-N when N > 1.

    Metrics are computed over the concatenation of all batches (not averaged per batch); the visibility
    mask is not applied (tracks are scored where the tracker put them, visible or not). Also returns
    the static baseline's (``*_static``: no point moves), ``ms_per_sample``, the wall time of
    :meth:`generate` per generated flow, and (N > 1) ``sample_spread_px``, the mean distance of a sample's
    points from the mean of the N samples, and the N samples' mean errors (``*_mean_sample``).
    Batches go to ``module``'s device (``device`` is the fallback of a module without parameters).
    """
    module.eval()
    device = _device_of(module, device)
    g = torch.Generator(device=device).manual_seed(seed)
    preds, samples, gts, seconds, count = [], [], [], 0.0, 0
    for batch in batches:
        batch = batch.to(device)
        t0 = time.perf_counter()
        flows = module.generate(batch, num_samples, generator=g)  # B×N×V×L×K×2
        seconds += time.perf_counter() - t0
        count += flows.shape[0] * flows.shape[1]
        preds.append(flows[:, 0].cpu())
        samples.append(flows.cpu())
        gts.append(batch.get(FLOW_POINTS).float().cpu())
    pred, gt = torch.cat(preds), torch.cat(gts)
    out = flow_metrics(pred, gt, threshold_px)
    out.update(static_metrics(gt, threshold_px))
    if num_samples > 1:
        every = torch.cat(samples)
        out.update(best_of_n_metrics(every, gt, threshold_px))
        out.update(mean_sample_metrics(every, gt, threshold_px))
        out["sample_spread_px"] = float((every - every.mean(1, keepdim=True)).norm(dim=-1).mean())
    out["ms_per_sample"] = 1000.0 * seconds / max(count, 1)
    return out


STATIC_ADE_FACTOR = 0.7  # target: ADE on moving points ≤ 0.7 × the static prediction's
BEST_OF_N_FACTOR = 0.9  # target: best-of-N ADE ≤ 0.9 × the mean sample's (samples that differ)


def action_targets(metrics: dict[str, float]) -> list[TargetRecord]:
    """The action module's targets from :func:`evaluate_module`'s metrics: ADE(moving) ≤ 0.7 × static, and
    (N > 1; NaN otherwise, never met) best-of-N ADE(all) ≤ 0.9 × the mean sample's."""
    nan = float("nan")
    return [
        at_most_times_baseline(
            "ADE(moving)",
            metrics["ade_moving"],
            "static",
            metrics["ade_moving_static"],
            STATIC_ADE_FACTOR,
            " px",
        ),
        at_most_times_baseline(
            "best-of-N ADE(all)",
            metrics.get("ade_all_best", nan),
            "mean sample",
            metrics.get("ade_all_mean_sample", nan),
            BEST_OF_N_FACTOR,
            " px",
        ),
    ]


def _device_of(module: nn.Module, fallback: str | torch.device = "cpu") -> torch.device:
    if any(True for _ in module.parameters()) or any(True for _ in module.buffers()):
        return module_device(module)
    return torch.device(fallback)


def train(cfg: Any, store: Any, run_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Train ``cfg.action`` on ``store``'s train split, validating on its val split; returns the summary."""
    acfg: ActionConfig = cfg.action
    tcfg = dataclasses.replace(acfg.train, device=section_device(cfg, acfg.train))
    store = open_store(store, cfg)
    # h: what the store samples (it was opened for it), the config's for a store-like object without one
    shapes = action_shapes(DataSpec.from_store(store, history=getattr(store, "history", cfg.data.history)))
    torch.manual_seed(acfg.train.seed)
    module = make_action_module(acfg, shapes)
    loss = make_action_loss(module)
    val = validation_batches(store, acfg, seed=acfg.train.seed)

    def validate(ema: nn.Module) -> dict[str, float]:
        return evaluate_module(ema, val, acfg.eval_samples, acfg.moving_threshold_px, tcfg.seed, tcfg.device)

    trainer = Trainer(
        NAME,
        module,
        loss,
        lambda bs: store.sample(bs, split="train"),
        tcfg,
        run_dir,
        config=_arch_config(acfg, shapes),
        validate=validate,
        progress=progress,
    )
    result = trainer.train()
    result["ckpt"] = str(trainer.ckpt.latest())
    result["parameters"] = sum(p.numel() for p in module.parameters())
    return result


def evaluate(
    cfg: Any,
    store: Any,
    ckpt: str | Path,
    out_dir: str | Path | None = None,
    num_samples: int | None = None,
) -> dict[str, Any]:
    """Metrics of a checkpoint on ``store``'s held-out episodes (printed; JSON in ``out_dir`` if given).

    ``num_samples``: N of the best-of-N figures (default ``action.eval_samples``), drawn at the training
    seed. The result's ``targets`` (:func:`action_targets`) are printed as one line too."""
    if store is None:
        raise InputError("eval action: --store is required (the held-out episodes to score)")
    acfg: ActionConfig = cfg.action
    device = section_device(cfg, acfg.train)
    module = load_action_module(ckpt, device)
    store = open_store(store, cfg)
    batches = validation_batches(store, acfg, seed=acfg.train.seed)
    n = acfg.eval_samples if num_samples is None else int(num_samples)
    metrics = evaluate_module(module, batches, n, acfg.moving_threshold_px, acfg.train.seed, device)
    targets = action_targets(metrics)
    result = {
        "ckpt": str(ckpt),
        "variant": module.cfg.variant,
        "num_samples": n,
        **metrics,
        "targets": targets,
    }
    print(
        f"action [{module.cfg.variant}] held-out: ADE(moving) {metrics['ade_moving']:.3f} px, "
        f"LTDR(moving) {metrics['ltdr_moving']:.3f}, ADE(all) {metrics['ade_all']:.3f} px, "
        f"{metrics['ms_per_sample']:.2f} ms/sample"
    )
    print(targets_line("action", targets))
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(out_dir) / "action_eval.json", json.dumps(result, indent=2))
        result["flows_png"] = str(write_flow_comparison(module, batches[0], Path(out_dir) / "flows.png"))
    return result


def write_flow_comparison(module: nn.Module, batch: TensorDictBase, path: Path, clips: int = 3) -> Path:
    """A PNG of true vs sampled flows over the last history frame of the first ``clips`` clips of ``batch``.

    The clips are sampled on ``module``'s device (with a generator there) and drawn from CPU copies.
    """
    device = _device_of(module)
    batch = batch[:clips].cpu()
    with torch.no_grad():
        gen = torch.Generator(device=device).manual_seed(0)
        pred = module.generate(batch.to(device), 1, generator=gen)[:, 0].cpu()
    last = batch.get(HISTORY_PIXELS)[:, -1].cpu()  # N×V×3×H×W
    image = flow_comparison(last, batch.get(FLOW_POINTS).float().cpu(), batch.get(FLOW_VISIBLE).cpu(), pred)
    return write_png(path, image)
