"""Train/eval separation: the closed loop never starts from an init state a training demo started from.

    check_train_eval_states(cfg)                      # the recipe: what cfg.collect may collect from
    check_policy_train_states(cfg, ckpt, "libero_10", [5], 50)  # eval: what the checkpoint records

As LIBERO does, demos come from random placements (``collect.placements=random``: ids from 1,000,000 on,
never a fixed init state) and evaluation from LIBERO's 50 fixed init states per task. Demos collected from
fixed init states must leave the evaluated ones alone; ``eval.allow_train_states=true`` lets a diagnostic
(such as dp on its own training states) evaluate there anyway.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from flip_rl.checkpoint import TRAIN_INIT_STATES
from flip_rl.config import FlipConfig
from flip_rl.errors import InputError
from flip_rl.modules.pretrained import read_provenance

LIBERO_INIT_STATES = 50  # fixed init states per LIBERO task

_FIX = "eval.allow_train_states=true only for diagnostics on training states"


def collect_init_states(cfg: FlipConfig, num_init_states: int = LIBERO_INIT_STATES) -> range:
    """The fixed init states collection may start demos from: ``collect.init_state_offset`` on, as many as
    ``episodes_per_task × max_attempts_factor`` and at most up to the task's ``num_init_states``; empty with
    random placements or imported demos (``data.hdf5``)."""
    c = cfg.collect
    if c.placements != "fixed" or cfg.data.hdf5:
        return range(0)
    start = int(c.init_state_offset)
    return range(start, max(start, min(start + c.episodes_per_task * c.max_attempts_factor, num_init_states)))


def eval_init_states(cfg: FlipConfig, episodes: int | None = None) -> range:
    """The init states the closed loop starts from: ``eval.init_state_offset`` on, ``episodes`` (default
    ``eval.episodes_per_task``) of them."""
    start = int(cfg.eval.init_state_offset)
    return range(start, start + int(cfg.eval.episodes_per_task if episodes is None else episodes))


def _span(ids: Iterable[int]) -> str:
    ids = sorted(ids)
    return "none" if not ids else str(ids[0]) if len(ids) == 1 else f"{ids[0]}-{ids[-1]}"


def check_train_eval_states(cfg: FlipConfig, num_init_states: int = LIBERO_INIT_STATES) -> None:
    """Refuse a config whose demos may come from the fixed init states its evaluation starts from (one
    :class:`InputError` naming both ranges and the fix), unless ``eval.allow_train_states``."""
    if cfg.eval.allow_train_states:
        return
    train, evaluated = collect_init_states(cfg, num_init_states), eval_init_states(cfg)
    if set(train) & set(evaluated):
        c = cfg.collect
        raise InputError(
            f"the demos may start from fixed init states {_span(train)} (collect.init_state_offset="
            f"{c.init_state_offset}, episodes_per_task × max_attempts_factor = {c.episodes_per_task} × "
            f"{c.max_attempts_factor}) and evaluation starts from {_span(evaluated)} (eval.init_state_offset="
            f"{cfg.eval.init_state_offset}, {len(evaluated)} episodes per task): use collect.placements=random "
            f"or eval.init_state_offset>={train.stop} ({_FIX})"
        )


def recorded_train_states(policy_ckpt: str | Path) -> dict[str, list[int]] | None:
    """The init states of a policy checkpoint's training demos, per task (``"libero_10/5"``), as its config
    record holds them; None where it holds none (written before the record, or demos without ids)."""
    record = read_provenance(policy_ckpt).get(TRAIN_INIT_STATES)
    return {str(k): [int(i) for i in v] for k, v in record.items()} if isinstance(record, Mapping) else None


def check_policy_train_states(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    suite: str,
    tasks: Sequence[int],
    episodes: int,
    init_state_ids: Mapping[int, Sequence[int]] | None = None,
) -> None:
    """Refuse a closed loop over ``episodes`` init states per task (``eval.init_state_offset`` on, or the
    given ``init_state_ids`` per task) that starts from an init state the policy checkpoint records among its
    training demos' (one :class:`InputError`), unless ``eval.allow_train_states``."""
    trained = recorded_train_states(policy_ckpt)
    if cfg.eval.allow_train_states or not trained:
        return
    for task_id in tasks:
        key = f"{suite}/{int(task_id)}"
        evaluated = (
            eval_init_states(cfg, episodes)
            if init_state_ids is None
            else sorted(int(i) for i in init_state_ids[int(task_id)])
        )
        both = set(trained.get(key, ())) & set(evaluated)
        if both:
            raise InputError(
                f"policy checkpoint {policy_ckpt} was trained on demos of {key} that start from init states "
                f"{_span(both)}, among the evaluation's {_span(evaluated)} (eval.init_state_offset="
                f"{cfg.eval.init_state_offset}, {len(evaluated)} episodes per task): use a higher "
                f"eval.init_state_offset, or train on demos collected with collect.placements=random ({_FIX})"
            )
