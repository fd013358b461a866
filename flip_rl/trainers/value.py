"""Training and evaluation of the LIV value module (``flip-rl train value`` / ``flip-rl eval value``).

    result = train(cfg, store, run_dir)           # checkpoints in run_dir/ckpt (EMA weights kept)
    metrics = evaluate(cfg, store, run_dir)       # value-curve metrics on held-out demos (+ plot)
    value = load_value_module(run_dir)            # LIVValue rebuilt from the checkpoint's own config

``cfg`` is a :class:`~flip_rl.config.FlipConfig` (its ``value`` section is used) or a ``ValueConfig``;
``store`` is a ClipStore or the path of one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from flip_rl.config import DataConfig, ValueConfig
from flip_rl.data.spec import DataSpec
from flip_rl.data.store import open_store
from flip_rl.data.value_samples import (
    LIVSubtrajectorySampler,
    clip_indices,
    curve_episodes,
    failed_episodes,
    successful_episodes,
    view_pixels,
)
from flip_rl.errors import InputError
from flip_rl.io import write_text_atomic
from flip_rl.metrics.targets import TargetRecord, at_least_threshold, targets_line
from flip_rl.metrics.value import curve_metrics, rollout_auc, success_auc
from flip_rl.modules.value import LIVValue, build_value_module, load_value_module
from flip_rl.objectives.value import LIVLoss
from flip_rl.trainers.distributed import rank_seed
from flip_rl.trainers.trainer import Trainer, section_device
from flip_rl.viz.values import plot_value_curves


def value_config(cfg: Any) -> ValueConfig:
    """The ValueConfig of a FlipConfig (or the ValueConfig itself)."""
    vcfg = getattr(cfg, "value", cfg)
    if not isinstance(vcfg, ValueConfig):
        raise InputError(f"value trainer: expected a FlipConfig or ValueConfig, got {type(cfg).__name__}")
    return vcfg


def architecture_config(vcfg: ValueConfig, image_size: int, embedding_dim: int) -> dict[str, Any]:
    """What a checkpoint needs to rebuild the module (the ValueConfig less its training settings). A resume
    compares its ``net`` fields only: the sampling fields (``pairing``, ``random_start``, ...; lifetime
    ``loss``) may change, and a checkpoint written before one of them existed resumes."""
    value = dataclasses.asdict(vcfg)
    value.pop("train")
    return {"value": value, "image_size": image_size, "embedding_dim": embedding_dim}


def _device(cfg: Any, vcfg: ValueConfig) -> str:
    return section_device(cfg, vcfg.train)


def _module_device(module: torch.nn.Module) -> torch.device:
    return next(module.parameters()).device


@torch.no_grad()
def value_curves(module: LIVValue, store: Any, episodes: list[tuple[int, int]]) -> list[torch.Tensor]:
    """Value curves (one ``T`` tensor per episode) of ``module`` under each episode's own instruction."""
    language = torch.as_tensor(store.language_table, dtype=torch.float32)
    batch = module.network.cfg.eval_batch
    return [
        module.value_curve(view_pixels(store.episode(eid), module.network.view, eid), language[task], batch)
        for eid, task in episodes
    ]


@torch.no_grad()
def value_metrics(module: LIVValue, store: Any, split: str = "val") -> dict[str, Any]:
    """Curve metrics on held-out successful demos, success AUC where failures exist, and language swaps."""
    module.eval()
    episodes, used_split = successful_episodes(store, split)
    if not episodes:
        raise InputError("value eval: the store has no successful episode to draw value curves on")
    curves = value_curves(module, store, episodes)
    out: dict[str, Any] = curve_metrics(curves)
    out["value_first"] = float(sum(c[0] for c in curves) / len(curves))
    out["value_last"] = float(sum(c[-1] for c in curves) / len(curves))
    language = torch.as_tensor(store.language_table, dtype=torch.float32)
    n_tasks = language.shape[0]
    if n_tasks > 1:  # the goal state under another task's instruction should score lower
        wrong = []
        for (eid, task), curve in zip(episodes, curves, strict=True):
            frames = view_pixels(store.episode(eid), module.network.view, eid)
            goal = frames[clip_indices(torch.tensor(frames.shape[0] - 1), module.clip_length)]
            other = language[(task + 1) % n_tasks]
            v = module.score(
                goal[None, :, None].to(_module_device(module)), other[None].to(_module_device(module))
            )
            wrong.append(float(curve[-1]) - float(v[0]))
        out["goal_margin_vs_other_language"] = sum(wrong) / len(wrong)
    failures = failed_episodes(store)
    out["n_failures"] = len(failures)
    if failures:
        fail_curves = value_curves(module, store, failures)
        out["success_auc"] = success_auc([float(c[-1]) for c in curves], [float(c[-1]) for c in fail_curves])
    else:
        out["success_auc"] = math.nan
    out["split"] = used_split  # "train" only when the store has no held-out successful demo
    out["episodes"] = [e for e, _ in episodes]
    return out


def train(cfg: Any, store: Any, run_dir: str | Path) -> dict[str, Any]:
    """Train the LIV value module on ``store``; checkpoints (EMA kept) go to ``run_dir/ckpt``.

    Returns the Trainer's summary plus ``ckpt`` (latest checkpoint path) and ``val`` (held-out loss terms and
    value-curve metrics of the EMA weights).
    """
    vcfg = value_config(cfg)
    store = open_store(store, cfg)
    # neither h nor flows are used (the value module reads its own clips of frames): an episode store will do
    data = getattr(cfg, "data", DataConfig())
    spec = DataSpec.from_store(store, history=data.history, flows=False)
    image_size, embedding_dim = spec.image_size, spec.embedding_dim
    tcfg = dataclasses.replace(vcfg.train, device=_device(cfg, vcfg))
    module = build_value_module(vcfg, image_size, embedding_dim)
    loss = LIVLoss(module, vcfg)
    # each torchrun rank its own sub-trajectories
    train_samples = LIVSubtrajectorySampler(store, "train", vcfg, seed=rank_seed(tcfg.seed))
    try:
        val_samples = LIVSubtrajectorySampler(store, "val", vcfg, augment=False, seed=tcfg.seed + 1)
    except InputError:
        val_samples = None

    def validate(ema: torch.nn.Module) -> dict[str, float]:
        metrics: dict[str, float] = {}
        device = next(ema.parameters()).device
        if val_samples is not None:
            val_loss = LIVLoss(ema, vcfg)
            val_samples.generator.manual_seed(tcfg.seed + 1)  # the same held-out batches every time
            sums: dict[str, float] = {}
            for _ in range(vcfg.val_batches):
                terms = val_loss(val_samples.sample(tcfg.batch_size).to(device))
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
            metrics.update({k: v / vcfg.val_batches for k, v in sums.items()})
            metrics["loss"] = sum(v for k, v in metrics.items() if k.startswith("loss_"))
        curves = value_metrics(ema, store)
        metrics.update({k: float(v) for k, v in curves.items() if isinstance(v, (int, float))})
        return metrics

    trainer = Trainer(
        "value",
        module,
        loss,
        train_samples.sample,
        tcfg,
        run_dir,
        config=architecture_config(vcfg, image_size, embedding_dim),
        validate=validate,
    )
    result = trainer.train()
    result["ckpt"] = str(trainer.ckpt.latest())
    return result


SPEARMAN_TARGET = 0.8  # Spearman with time on held-out demos, averaged per demo
ROLLOUT_AUC_TARGET = 0.9  # ROC-AUC between successful and failed closed-loop rollouts

RolloutScorer = Callable[[LIVValue, Any], dict[str, Any]]


def value_targets(metrics: dict[str, Any]) -> list[TargetRecord]:
    """The value module's targets: Spearman with time (per held-out demo, averaged) ≥ 0.8 (time itself: 1),
    and, where ``metrics`` has ``rollout_auc``, the rollouts' ROC-AUC ≥ 0.9 (chance: 0.5)."""
    out = [at_least_threshold("Spearman with time", metrics["spearman"], "time", 1.0, SPEARMAN_TARGET)]
    if "rollout_auc" in metrics:
        out.append(
            at_least_threshold("rollout ROC-AUC", metrics["rollout_auc"], "chance", 0.5, ROLLOUT_AUC_TARGET)
        )
    return out


def evaluate(
    cfg: Any,
    store: Any,
    ckpt: str | Path,
    out_dir: str | Path | None = None,
    rollout_scores: RolloutScorer | None = None,
) -> dict[str, Any]:
    """Value-curve metrics of a checkpoint on ``store``; with ``out_dir``, also writes
    ``value_metrics.json`` and ``value_curves.png`` there. The ``targets`` (:func:`value_targets`) are
    printed as one line.

    ``rollout_scores(module, store)``: the scores of closed-loop rollouts
    (:func:`flip_rl.evaluation.value_rollouts.rollout_scorer`), a dict with ``success_scores`` and
    ``failure_scores`` (lists of floats) and anything else to keep under ``rollouts``; their ROC-AUC
    (:func:`~flip_rl.metrics.value.rollout_auc`, refused with fewer than 10 of either) becomes ``rollout_auc``.
    """
    if store is None:
        store = getattr(getattr(cfg, "data", None), "store", None)
        if store is None or not Path(store).exists():
            raise InputError("eval value: give the clip store (--store STORE)")
    module = load_value_module(ckpt, _device(cfg, value_config(cfg)))
    store = open_store(store, cfg)
    metrics = value_metrics(module, store)
    metrics["ckpt"] = str(ckpt)
    metrics["clip_length"] = module.clip_length
    if rollout_scores is not None:
        scores = rollout_scores(module, store)
        metrics["rollout_auc"] = rollout_auc(scores["success_scores"], scores["failure_scores"])
        metrics["rollouts"] = scores
    metrics["targets"] = value_targets(metrics)
    print(targets_line("value", metrics["targets"]))
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        episodes = curve_episodes(store, module.network.cfg.max_plot_episodes)
        curves = value_curves(module, store, episodes)
        titles = [f"ep {e}: {store.tasks[t].get('language_instruction', t)}" for e, t in episodes]
        label = f"clip_length={module.clip_length}"
        plot_value_curves({label: curves}, out_dir / "value_curves.png", titles, module.value_scale)
        write_text_atomic(out_dir / "value_metrics.json", json.dumps(metrics, indent=2, default=str))
        metrics["plot"] = str(out_dir / "value_curves.png")
    return metrics
