"""The acting ladder: one closed-loop table that says which part of the agent fails.

    result = run_ladder(cfg, "runs/tiny")        # cfg.ladder.rows, cfg.ladder.episodes_per_task

Each row of :data:`~flip_rl.evaluation.ladder_rows.LADDER_ROWS` acts on the same task(s) (``cfg.env``) and
the same LIBERO init states, ``cfg.ladder.episodes_per_task`` episodes per task, into
``run_dir/ladder/<row>/episodes.jsonl`` (resumable episode by episode, as the closed loop):

    expert                        :func:`~flip_rl.evaluation.expert_eval.evaluate_expert`
    oracle_f / oracle_v / ...     the policy on oracle plans (``eval.planner=oracle``, ``eval.workers=1``)
    flip_f / ... / flip_nv_fv     the policy on beam-search plans over the run's world model
                                  (``eval.planner=world_model``; ``planner.use_value`` of the row)
    dp, train_state_dp            the dp policy, no planner

With ``eval.compare_oracle`` (one worker) the world-model rows also plan with the oracle at each planning call,
without acting on it: their episodes record the world-model plans' error against the oracle's (the table's
"plan ADE vs oracle" column) and their videos show both plans (:mod:`flip_rl.evaluation.plan_compare`).

The policy of variant ``v`` is ``run_dir/policy_<v>/ckpt``. ``eval`` rows start at the init states
``eval.init_state_offset`` on; ``train`` rows at those the policy's training demos (the store's ``train``
split, ``run_dir/<data.store>``) started from, fixed ids or random placements. The finished table is
``run_dir/ladder/ladder.md`` and ``ladder.json`` (:mod:`flip_rl.evaluation.ladder_table`).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from flip_rl.config import FlipConfig, config_to_dict
from flip_rl.data.store import ClipStore
from flip_rl.envs.experts import make_expert
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import check_compare_oracle, evaluate_closed_loop
from flip_rl.evaluation.dispatch import evaluate_with_oracle_plans
from flip_rl.evaluation.expert_eval import evaluate_expert
from flip_rl.evaluation.ladder_rows import LADDER_ROWS, LadderRow, get_row, ordered_rows, row_variants
from flip_rl.evaluation.ladder_table import ladder_markdown, ladder_summary
from flip_rl.evaluation.policy_diagnostics import demo_init_state_id
from flip_rl.io import write_text_atomic
from flip_rl.planners.oracle import check_oracle_tasks
from flip_rl.trainers.policy import labelled_episodes

__all__ = [
    "LADDER_ROWS",
    "LadderRow",
    "check_oracle_tasks",
    "evaluate_row",
    "get_row",
    "ordered_rows",
    "policy_ckpt",
    "row_config",
    "row_request",
    "row_init_state_ids",
    "row_variants",
    "run_ladder",
    "train_init_state_ids",
]

LADDER_DIR = "ladder"
ROW_FILE = "row.json"  # in a row's folder once all its episodes are in: what the row was asked for
# eval settings that change no outcome: left out of a row's request (a finished row is not run again for them)
NO_OUTCOME_FIELDS = ("workers", "video", "compare_oracle")


def row_config(cfg: FlipConfig, row: LadderRow) -> FlipConfig:
    """A copy of ``cfg`` set for ``row``: ``policy.variant``, ``eval.planner`` (and ``eval.workers = 1`` for
    the oracle, which plans for one env), ``planner.use_value``, and ``eval.allow_train_states`` for the rows
    that evaluate on the training demos' init states."""
    out = copy.deepcopy(cfg)
    if row.variant is not None:
        out.policy.variant = row.variant
    if row.planner != "none":
        out.eval.planner = row.planner
    if row.planner == "oracle":
        out.eval.workers = 1
    out.planner.use_value = row.use_value
    if row.init_states == "train":
        out.eval.allow_train_states = True
    return out


def policy_ckpt(run_dir: str | Path, row: LadderRow) -> Path:
    """``run_dir/policy_<variant>/ckpt`` of the row's policy; a missing one raises :class:`InputError`."""
    if row.variant is None:
        raise InputError(f"ladder row {row.name!r}: the scripted expert acts, no policy checkpoint")
    ckpt = Path(run_dir) / f"policy_{row.variant}" / "ckpt"
    if not (ckpt / "latest").exists():
        raise InputError(
            f"ladder row {row.name!r}: no policy checkpoint at {ckpt} (train it with the recipe's "
            "train_ladder_policies stage)"
        )
    return ckpt


def train_init_state_ids(
    store: Any, suite: str, tasks: Sequence[int], labelled_per_task: int = 0
) -> dict[int, list[int]]:
    """Per task of ``tasks``, the init states its ``train``-split demos in ``store`` started from (in episode
    order, once each): LIBERO fixed ids 0-49 or random placements (ids >= 1,000,000), read from each demo's
    HDF5 attributes (:func:`~flip_rl.evaluation.policy_diagnostics.demo_init_state_id`). With
    ``labelled_per_task`` = N > 0, only the demos whose actions trained the policy
    (``policy.labelled_episodes_per_task``: :func:`~flip_rl.trainers.policy.labelled_episodes`)."""
    out: dict[int, list[int]] = {int(t): [] for t in tasks}
    episodes = store.episodes
    ids = list(store.episode_ids("train"))
    if labelled_per_task:
        labelled = labelled_episodes(store, labelled_per_task) or {}
        keep = {int(i) for task_ids in labelled.values() for i in task_ids}
        ids = [eid for eid in ids if int(eid) in keep]
    for eid in ids:
        info = episodes[eid]
        if info.get("task_id") is None or info.get("suite") is None:
            raise InputError(f"store episode {eid} records no suite / task_id; cannot tell its LIBERO task")
        if info["suite"] != suite or int(info["task_id"]) not in out:
            continue
        init = demo_init_state_id(store, eid)
        if init not in out[int(info["task_id"])]:
            out[int(info["task_id"])].append(init)
    return out


def row_init_state_ids(
    cfg: FlipConfig, row: LadderRow, store: Any | Callable[[], Any]
) -> dict[int, list[int]] | None:
    """The init states of ``row`` per task: None for ``eval`` rows (the closed loop's, from
    ``eval.init_state_offset``), the policy's training demos' (:func:`train_init_state_ids`: those whose
    actions it trained on, ``policy.labelled_episodes_per_task``) for ``train`` rows.
    ``store``: a ClipStore, or a callable opening one (called for ``train`` rows only)."""
    if row.init_states == "eval":
        return None
    store = store() if callable(store) else store
    return train_init_state_ids(
        store, cfg.env.suite, cfg.env.tasks, labelled_per_task=int(cfg.policy.labelled_episodes_per_task)
    )


def _open_store(cfg: FlipConfig, run_dir: Path) -> Callable[[], Any]:
    def open_store() -> Any:
        path = run_dir / cfg.data.store
        if not (path / "store.json").exists():
            raise InputError(f"train init states: no clip store at {path}")
        return ClipStore.open(path, history=cfg.data.history)

    return open_store


def evaluate_row(
    cfg: FlipConfig,
    row: LadderRow | str,
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    episodes: int | None = None,
    store: Any = None,
    expert_factory: Callable[[str, int], ScriptedExpert] = make_expert,
    **kwargs: Any,
) -> dict[str, Any]:
    """Run one ladder row into ``out_dir`` (resumable per episode) and return its pooled result.

    ``episodes`` per task (default ``cfg.ladder.episodes_per_task``); ``store``: the store of the ``train``
    rows' demos (default ``run_dir/<data.store>``); ``expert_factory``: the oracle rows' expert check
    (:func:`check_oracle_tasks`). ``kwargs`` go to the evaluator (``make_env``, ``num_init_states``, ``agent``,
    ``oracle``: fakes in tests). ``eval.compare_oracle`` is for the world-model rows only (an
    :class:`InputError` for another row; :func:`run_ladder` turns it off for them)."""
    row = get_row(row) if isinstance(row, str) else row
    if cfg.eval.compare_oracle and row.planner != "world_model":
        raise InputError(
            f"ladder row {row.name!r}: eval.compare_oracle compares world-model plans with the oracle's, but "
            f"this row plans with {row.planner!r}; expected a world_model row "
            f"({', '.join(n for n, r in LADDER_ROWS.items() if r.planner == 'world_model')})"
        )
    run_dir = Path(run_dir)
    episodes = int(cfg.ladder.episodes_per_task if episodes is None else episodes)
    rcfg = row_config(cfg, row)
    init_ids = row_init_state_ids(rcfg, row, store if store is not None else _open_store(cfg, run_dir))
    if init_ids is not None:
        short = {t: len(ids) for t, ids in init_ids.items() if len(ids) < episodes}
        if short:
            t, n = next(iter(short.items()))
            raise InputError(
                f"ladder row {row.name!r}: {episodes} episodes per task, but the training demos of "
                f"{cfg.env.suite}/{t} started from {n} init states; set ladder.episodes_per_task <= {n}"
            )
    common = {"episodes": episodes, "out_dir": out_dir, "init_state_ids": init_ids, **kwargs}
    if row.variant is None:
        return evaluate_expert(rcfg, **common)
    ckpt = policy_ckpt(run_dir, row)
    if row.planner == "oracle":
        check_oracle_tasks(rcfg.env.suite, rcfg.env.tasks, expert_factory)
        return evaluate_with_oracle_plans(rcfg, ckpt, **common)
    world_model = run_dir if row.planner == "world_model" else None
    return evaluate_closed_loop(rcfg, ckpt, world_model, **common)


def row_request(cfg: FlipConfig, row: LadderRow, run_dir: str | Path, episodes: int) -> dict[str, Any]:
    """What a finished row was asked for (its ``row.json``): the row, episodes per task, the env, eval and
    planner settings of its config (less the worker count, videos and ``compare_oracle``, which change no
    outcome) and the policy checkpoint's latest step. A row asked for the same again is skipped."""
    rcfg = row_config(cfg, row)
    latest = Path(run_dir) / f"policy_{row.variant}" / "ckpt" / "latest"
    return json.loads(
        json.dumps(
            {
                "row": row.name,
                "episodes_per_task": int(episodes),
                "env": config_to_dict(rcfg.env),
                "eval": {k: v for k, v in config_to_dict(rcfg.eval).items() if k not in NO_OUTCOME_FIELDS},
                "planner": config_to_dict(rcfg.planner),
                "policy_ckpt": latest.read_text().strip() if latest.exists() else None,
            }
        )
    )


def run_ladder(
    cfg: FlipConfig,
    run_dir: str | Path,
    rows: Sequence[str] | None = None,
    *,
    episodes: int | None = None,
    row_kwargs: Mapping[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Evaluate each row of ``rows`` (default ``cfg.ladder.rows``; in the ladder's order) into
    ``run_dir/ladder/<row>/`` and write ``run_dir/ladder/ladder.md`` and ``ladder.json``; the ladder's JSON
    (:func:`~flip_rl.evaluation.ladder_table.ladder_summary`) with ``evaluated`` / ``skipped`` row names.

    A row whose ``row.json`` records this request (:func:`row_request`) is finished and skipped; an
    interrupted one continues its episode log. Every row's policy checkpoint is checked before any row runs.
    ``eval.compare_oracle`` applies to the world-model (``flip_*``) rows, its one-worker need checked first.
    ``row_kwargs[name]``: extra :func:`evaluate_row` arguments."""
    run_dir = Path(run_dir)
    names = list(cfg.ladder.rows if rows is None else rows)
    todo = ordered_rows(names)
    if not todo:
        raise InputError("ladder: no rows to evaluate (ladder.rows is empty)")
    episodes = int(cfg.ladder.episodes_per_task if episodes is None else episodes)
    ladder_dir = run_dir / LADDER_DIR
    requests = {row.name: row_request(cfg, row, run_dir, episodes) for row in todo}
    finished = {
        row.name
        for row in todo
        if (ladder_dir / row.name / ROW_FILE).exists()
        and json.loads((ladder_dir / row.name / ROW_FILE).read_text()).get("request") == requests[row.name]
    }
    for row in todo:
        if row.variant is not None and row.name not in finished:
            policy_ckpt(run_dir, row)  # a missing checkpoint: refused before hours of other rows
            if row.planner == "world_model":
                check_compare_oracle(row_config(cfg, row))
    uncompared = copy.deepcopy(cfg)
    uncompared.eval.compare_oracle = False
    evaluated, skipped = [], []
    for row in todo:
        out = ladder_dir / row.name
        request, done = requests[row.name], out / ROW_FILE
        if row.name in finished:
            skipped.append(row.name)
            continue
        result = evaluate_row(
            cfg if row.planner == "world_model" else uncompared,
            row,
            run_dir,
            out,
            episodes=episodes,
            **(row_kwargs or {}).get(row.name, {}),
        )
        write_text_atomic(done, json.dumps({"request": request, "episodes": result["episodes"]}, indent=2))
        evaluated.append(row.name)
    summary = ladder_summary(ladder_dir, todo)
    summary["policies"] = {  # what the rows' policies were (the table names them)
        variant: {
            "checkpoint": requests[row.name]["policy_ckpt"],
            "labelled_episodes_per_task": int(cfg.policy.labelled_episodes_per_task),
        }
        for row in todo
        if (variant := row.variant) is not None
    }
    write_text_atomic(ladder_dir / "ladder.json", json.dumps(summary, indent=2))
    write_text_atomic(ladder_dir / "ladder.md", ladder_markdown(summary))
    return {**summary, "evaluated": evaluated, "skipped": skipped}
