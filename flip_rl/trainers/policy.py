"""Training and offline evaluation of the plan-conditioned diffusion policy.

    summary = train(cfg, "store", "runs/tiny/policy")        # checkpoints in runs/tiny/policy/ckpt
    policy = load_policy("runs/tiny/policy/ckpt")            # EMA weights + action normaliser
    metrics = evaluate(cfg, "store", "runs/tiny/policy/ckpt") # action MSE on held-out chunks, per DDIM steps

The plan conditions come from the store's ground-truth annotations (flow tracks, future frames).
Actions are normalised with min/max statistics of the store's action-labelled training rows; the
statistics live in the policy's buffers and so travel with every checkpoint (and its EMA copy). With
``policy.labelled_episodes_per_task = N`` only the first N action-labelled training episodes of each task
(by episode id) are sampled and fit the normalisers (:func:`labelled_episodes`); the others never reach
the policy.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from flip_rl.checkpoint import TRAIN_INIT_STATES, checkpoint_dir
from flip_rl.config import FlipConfig
from flip_rl.data.schema import ACTION, ACTION_MASK, PROPRIO
from flip_rl.data.spec import DataSpec
from flip_rl.data.store import open_store
from flip_rl.errors import InputError
from flip_rl.io import write_text_atomic

# load_policy, policy_config_from_checkpoint and the field lists live next to the policy class (re-exported)
from flip_rl.modules.policy import LEGACY_NETWORK_FIELDS as LEGACY_NETWORK_FIELDS
from flip_rl.modules.policy import RUNTIME_FIELDS, PlanConditionedDiffusionPolicy, PolicyDims, load_policy
from flip_rl.modules.policy import policy_config_from_checkpoint as policy_config_from_checkpoint
from flip_rl.objectives.policy import PolicyDiffusionLoss
from flip_rl.trainers.trainer import Trainer


def row_stats(
    store: Any,
    key: Any,
    split: str = "train",
    labelled_only: bool = False,
    episodes: Sequence[int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Per-dimension min and max of ``key`` over the rows of ``split``'s episodes (of ``episodes`` only when
    given; only the action-labelled rows with ``labelled_only``); None when no row has it."""
    low = high = None
    ids = list(store.episode_ids(split) if episodes is None else episodes)
    for eid in tqdm(ids, desc=f"{key} stats", disable=len(ids) < 50):
        rows = store.episode(eid)
        if key not in rows.keys(True):
            continue
        value = rows.get(key).float()
        value = value.reshape(-1, value.shape[-1])
        mask = rows.get(ACTION_MASK, None) if labelled_only else None
        if mask is not None:
            value = value[mask.reshape(-1).bool()]
        if value.numel() == 0:
            continue
        lo, hi = value.min(0).values, value.max(0).values
        low = lo if low is None else torch.minimum(low, lo)
        high = hi if high is None else torch.maximum(high, hi)
    return None if low is None else (low, high)


def action_stats(
    store: Any, split: str = "train", episodes: Sequence[int] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension min and max (A each) of the action-labelled rows of ``split``'s episodes (of
    ``episodes`` only, when given)."""
    stats = row_stats(store, ACTION, split, labelled_only=True, episodes=episodes)
    if stats is None:
        raise InputError(f"clip store: no action-labelled rows in split {split!r}; the policy needs actions")
    return stats


def set_normalizer_stats(
    policy: PlanConditionedDiffusionPolicy,
    store: Any,
    split: str = "train",
    episodes: Sequence[int] | None = None,
) -> None:
    """Fit the action normaliser (and the proprio normaliser, when the network has one) to ``split`` (to
    its ``episodes`` only, when given)."""
    policy.normalizer.set_stats(*action_stats(store, split, episodes))
    norm = policy.network.proprio_normalizer
    if norm is not None:
        stats = row_stats(store, PROPRIO, split, episodes=episodes)
        if stats is None:
            raise InputError(f"clip store: no {PROPRIO} rows in split {split!r} for policy.normalize_proprio")
        norm.set_stats(*stats)


def _task_key(entry: dict[str, Any]) -> str:
    """``"libero_10/5"`` for a store episode entry of a known LIBERO task, else ``"task <task_index>"``."""
    if entry.get("suite") is not None and entry.get("task_id") is not None:
        return f"{entry['suite']}/{entry['task_id']}"
    return f"task {entry['task_index']}"


def labelled_episodes(store: Any, per_task: int, split: str = "train") -> dict[str, list[int]] | None:
    """The ``split`` episode ids whose actions train the policy, per task: the first ``per_task``
    action-labelled ones of each task by id (all of them at 0). None for a store that does not describe its
    episodes (``store.episodes``), at 0: all its rows then. More than a task has is an :class:`InputError`."""
    if isinstance(per_task, bool) or not isinstance(per_task, int) or per_task < 0:
        raise InputError(f"policy.labelled_episodes_per_task={per_task!r}; expected an int >= 0 (0: all)")
    entries = getattr(store, "episodes", None)
    if entries is None:
        if per_task:
            raise InputError(
                f"policy.labelled_episodes_per_task={per_task}: the store does not describe its episodes' "
                "tasks (no store.episodes); use a clip store, or 0 for all episodes"
            )
        return None
    by_task: dict[str, list[int]] = {}
    for eid in store.episode_ids(split):
        if entries[eid].get("has_action", True):
            by_task.setdefault(_task_key(entries[eid]), []).append(int(eid))
    if per_task:
        for task, ids in by_task.items():
            if len(ids) < per_task:
                raise InputError(
                    f"policy.labelled_episodes_per_task={per_task}: {task} has {len(ids)} action-labelled "
                    f"{split!r} episode(s); expected at most {len(ids)} (or 0 for all)"
                )
    return {
        task: sorted(ids)[:per_task] if per_task else sorted(ids) for task, ids in sorted(by_task.items())
    }


def architecture(policy: PlanConditionedDiffusionPolicy, store: Any = None) -> dict[str, Any]:
    """The checkpointed description: network config (without runtime fields), data dims, the store's
    language encoder (the acting agent must embed instructions the same way), and where the store knows
    them, the tasks trained on and the init states their training demos started from."""
    desc = policy.describe()
    desc["policy"] = {k: v for k, v in desc["policy"].items() if k not in RUNTIME_FIELDS}
    meta = getattr(store, "meta", None)
    desc["language_encoder"] = meta.get("language_encoder") if isinstance(meta, dict) else None
    # the tasks of the action-labelled episodes ("libero_10/5"), where the store knows them: evaluating
    # on another task is refused (a checkpoint without the key predates it and is not checked)
    episodes = getattr(store, "episodes", None) or []
    tasks = {
        f"{e['suite']}/{e['task_id']}"
        for e in episodes
        if e.get("suite") is not None and e.get("task_id") is not None and e.get("has_action", True)
        if not e.get("dropped")
    }
    if tasks:
        desc["tasks"] = sorted(tasks)
    # the init state (or placement id) of each training demo, per LIBERO task: an eval there is refused
    states: dict[str, list[int]] = {}
    for e in episodes:
        if e.get("split") == "train" and not e.get("dropped") and e.get("init_state_id") is not None:
            if e.get("suite") is not None and e.get("task_id") is not None:
                states.setdefault(_task_key(e), []).append(int(e["init_state_id"]))
    if states:
        desc[TRAIN_INIT_STATES] = {task: sorted(ids) for task, ids in sorted(states.items())}
    return desc


def _val_batches(cfg: FlipConfig, store: Any, n_batches: int, batch_size: int) -> list[TensorDictBase]:
    split = "val" if list(store.episode_ids("val")) else "train"
    g = torch.Generator().manual_seed(cfg.seed + 12345)
    return [store.sample(batch_size, split=split, generator=g) for _ in range(n_batches)]


@torch.no_grad()
def action_errors(
    policy: PlanConditionedDiffusionPolicy,
    batches: list[TensorDictBase],
    steps: int | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """Masked MSE (env units and normalised) of DDIM-sampled chunks vs the data's, and time per chunk."""
    policy.eval()
    device = next(policy.parameters()).device
    g = torch.Generator().manual_seed(seed)
    se = se_norm = count = 0.0
    t0 = time.perf_counter()
    n_chunks = 0
    for batch in batches:
        batch = batch.to(device)
        pred = policy.sample(batch, steps=steps, generator=g)
        true = batch.get(ACTION).float()
        mask = batch.get(ACTION_MASK, torch.ones(true.shape[:2], dtype=torch.bool, device=device)).float()
        se += float((((pred - true) ** 2).mean(-1) * mask).sum())
        nt, np_ = policy.normalizer.normalize(true), policy.normalizer.normalize(pred)
        se_norm += float((((np_ - nt) ** 2).mean(-1) * mask).sum())
        count += float(mask.sum())
        n_chunks += true.shape[0]
    seconds = time.perf_counter() - t0
    count = max(count, 1.0)
    return {
        "action_mse": se / count,
        "action_mse_normalized": se_norm / count,
        "seconds_per_chunk": seconds / max(n_chunks, 1),
    }


def constant_baseline(policy: PlanConditionedDiffusionPolicy, batches: list[TensorDictBase]) -> float:
    """MSE of predicting the held-out chunks' own mean action (a floor any useful policy must beat)."""
    acts, masks = [], []
    for b in batches:
        a = b.get(ACTION).float()
        acts.append(a)
        masks.append(b.get(ACTION_MASK, torch.ones(a.shape[:2], dtype=torch.bool)).float())
    a, m = torch.cat(acts), torch.cat(masks)
    mean = (a * m[..., None]).sum((0, 1)) / m.sum().clamp_min(1)
    return float((((a - mean) ** 2).mean(-1) * m).sum() / m.sum().clamp_min(1))


def _train_config(cfg: FlipConfig):
    tc = cfg.policy.train
    if tc.device == "cpu" and cfg.device != "cpu":
        tc = dataclasses.replace(tc, device=cfg.device)
    return tc


def train(cfg: FlipConfig, store: Any, run_dir: str, progress: bool = True) -> dict[str, Any]:
    """Train the policy on ``store`` (a path or an opened ClipStore); checkpoints in ``run_dir/ckpt``.

    Returns the :class:`Trainer` summary plus ``action_low``/``action_high`` and the validation metrics
    (action MSE of the EMA policy with ``inference_steps`` DDIM steps on held-out chunks).
    """
    torch.manual_seed(cfg.seed)
    store = open_store(store, cfg)
    tc = _train_config(cfg)
    # the chunk length the store samples (open_store opens a path for cfg.policy.action_horizon)
    ta = getattr(store, "action_horizon", cfg.policy.action_horizon)
    spec = DataSpec.from_store(store, history=getattr(store, "history", cfg.data.history))
    dims = PolicyDims.from_spec(spec, ta)
    policy = PlanConditionedDiffusionPolicy(cfg.policy, dims)
    labelled = labelled_episodes(store, cfg.policy.labelled_episodes_per_task)
    ids = None if labelled is None else sorted(i for task_ids in labelled.values() for i in task_ids)
    if ids is not None and ids == sorted(store.episode_ids("train")):
        ids = None  # every training episode: the split's own sampler
    set_normalizer_stats(policy, store, "train", ids)
    low, high = policy.normalizer.low, policy.normalizer.high
    loss = PolicyDiffusionLoss(policy)
    generators: dict[int, torch.Generator] = {}

    def sample_batch(batch_size: int, rank: int = 0) -> TensorDictBase:
        if rank not in generators:
            generators[rank] = torch.Generator().manual_seed(cfg.seed * 1000 + rank + 1)
        if ids is None:
            return store.sample(batch_size, split="train", generator=generators[rank])
        return store.sample(batch_size, split="train", generator=generators[rank], episodes=ids)

    val = _val_batches(cfg, store, cfg.policy.eval_batches, tc.batch_size)

    def validate(ema_policy) -> dict[str, float]:
        out = action_errors(ema_policy, val, steps=None, seed=cfg.seed)
        out["baseline_mean_action_mse"] = constant_baseline(ema_policy, val)
        return out

    trainer = Trainer(
        "policy",
        policy,
        loss,
        sample_batch,
        tc,
        run_dir,
        config=architecture(policy, store),
        validate=validate,
        progress=progress,
    )
    summary = trainer.train()
    summary["action_low"] = low.tolist()
    summary["action_high"] = high.tolist()
    # the episodes whose actions trained the policy, per task (None: a store that does not describe them)
    summary["labelled_episodes"] = None if labelled is None else {t: len(v) for t, v in labelled.items()}
    summary["ckpt"] = str(Path(run_dir) / "ckpt")
    return summary


def checkpoint_path(ckpt_dir: str | Path) -> Path:
    """The checkpoint directory of a policy run dir (its ``ckpt/``), of a ``ckpt/`` or of one ``step_*`` dir."""
    return checkpoint_dir(ckpt_dir, "policy checkpoint")


def evaluate(cfg: FlipConfig, store: Any, ckpt: str | Path, out_dir: str | None = None) -> dict[str, Any]:
    """Offline evaluation of a policy checkpoint on a clip store.

    Masked action MSE on held-out chunks for each DDIM step count of ``eval_steps_sweep`` (and
    ``inference_steps``), against the mean-action baseline; writes ``out_dir/policy_eval.json``. The closed
    loop in LIBERO is :func:`flip_rl.evaluation.closed_loop.evaluate_closed_loop` (``flip-rl eval policy``
    without ``--store``, through :func:`flip_rl.evaluation.dispatch.evaluate_policy`).
    """
    if store is None:
        raise InputError(
            "policy evaluate: the offline evaluation needs a clip store (--store STORE); the closed loop in "
            "LIBERO is flip_rl.evaluation.closed_loop.evaluate_closed_loop (`flip-rl eval policy` without --store)"
        )
    store = open_store(store, cfg)
    policy = load_policy(ckpt, device=cfg.device, cfg=cfg.policy)
    batches = _val_batches(cfg, store, cfg.policy.eval_batches, cfg.policy.train.batch_size)
    sweep = sorted({*cfg.policy.eval_steps_sweep, cfg.policy.inference_steps})
    sweep = [s for s in sweep if 1 <= s <= policy.cfg.train_timesteps]
    by_steps = {
        str(s): action_errors(policy, batches, steps=s, seed=cfg.seed)
        for s in tqdm(sweep, desc="policy eval (DDIM steps)")
    }
    result = {
        "variant": policy.cfg.variant,
        "inference_steps": cfg.policy.inference_steps,
        **by_steps[str(cfg.policy.inference_steps)],
        "baseline_mean_action_mse": constant_baseline(policy, batches),
        "by_steps": by_steps,
        "chunks": sum(b.shape[0] for b in batches),
        "ckpt": str(ckpt),
    }
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(out_dir) / "policy_eval.json", json.dumps(result, indent=2))
    return result
