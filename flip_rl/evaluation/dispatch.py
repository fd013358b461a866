"""Policy evaluation, offline or closed loop: what ``flip-rl eval policy`` runs with or without ``--store``.

    result = evaluate_policy(cfg, None, "runs/tiny/policy")      # closed loop in LIBERO
    result = evaluate_policy(cfg, "stores/tiny", "runs/tiny/policy")  # offline action MSE

Without a store, the world model is the one whose ``action/ dynamics/ value/`` checkpoints sit in the run
directory above the policy's (``runs/tiny`` for ``runs/tiny/policy/ckpt``, see :func:`world_model_dir_of`).
With ``eval.planner=oracle`` the f / v / fv policies get the plans of a perfect world model instead: the
scripted expert's continuation from each replanning state (:class:`~flip_rl.planners.oracle.OraclePlanner`).
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path
from typing import Any

from flip_rl.agents.agent import ActingAgent
from flip_rl.config import FlipConfig
from flip_rl.data.language import make_language_encoder
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import check_one_worker, evaluate_closed_loop, make_agent_env
from flip_rl.evaluation.plan_compare import make_oracle_planner
from flip_rl.evaluation.value_rollouts import rollout_scorer
from flip_rl.planners.oracle import attach_recorded
from flip_rl.trainers import dispatch
from flip_rl.trainers import policy as policy_trainer
from flip_rl.trainers import value as value_trainer


def world_model_dir_of(policy_ckpt: str | Path) -> Path:
    """The run directory above a policy checkpoint (a run dir, its ``ckpt/`` or one ``step_*`` dir)."""
    path = policy_trainer.checkpoint_path(policy_ckpt)
    root = path.parent if path.parent.name == "ckpt" else path  # a step_* dir → its ckpt/
    return root.parent.parent if root.name == "ckpt" else root.parent


def evaluate_policy(
    cfg: FlipConfig, store: Any, ckpt: str | Path, out_dir: str | Path | None = None
) -> dict[str, Any]:
    """With a ``store``: :func:`flip_rl.trainers.policy.evaluate` (offline). Without one: the closed loop in
    LIBERO (``cfg.env.suite`` / ``tasks``, ``cfg.eval.episodes_per_task`` episodes from
    ``cfg.eval.init_state_offset``), :func:`~flip_rl.evaluation.closed_loop.evaluate_closed_loop`."""
    if store is not None:
        return policy_trainer.evaluate(cfg, store, ckpt, out_dir=None if out_dir is None else str(out_dir))
    path = policy_trainer.checkpoint_path(ckpt)
    if cfg.eval.planner == "oracle":
        return evaluate_with_oracle_plans(cfg, path, out_dir=out_dir)
    if cfg.eval.planner != "world_model":
        raise InputError(f"eval.planner={cfg.eval.planner!r}; expected one of {list(EVAL_PLANNERS)}")
    return evaluate_closed_loop(cfg, path, world_model_dir_of(path), out_dir=out_dir)


EVAL_PLANNERS = ("world_model", "oracle")


def make_oracle_agent(cfg: FlipConfig, policy_ckpt: str | Path) -> ActingAgent:
    """The trained f / v / fv policy acting on oracle plans (:class:`~flip_rl.planners.oracle.OraclePlanner`
    at the policy's image size, plan horizon and the config's views; tracks with the annotation's tolerances)."""
    policy = policy_trainer.load_policy(policy_ckpt, device=cfg.device, cfg=cfg.policy)
    if not (policy.network.use_flow or policy.network.use_video):
        raise InputError(
            f"eval.planner=oracle: policy variant {policy.cfg.variant!r} takes no plan (use f, v or fv)"
        )
    planner = make_oracle_planner(cfg, policy.dims)
    encoder_name = getattr(policy, "language_encoder_name", None) or cfg.data.language_encoder
    return ActingAgent(
        policy,
        planner,
        n_action_steps=cfg.policy.n_action_steps,
        language_encoder=make_language_encoder(encoder_name),
    ).to(cfg.device)


def evaluate_with_oracle_plans(
    cfg: FlipConfig, policy_ckpt: str | Path, out_dir: str | Path | None = None, **kwargs: Any
) -> dict[str, Any]:
    """:func:`~flip_rl.evaluation.closed_loop.evaluate_closed_loop` with :func:`make_oracle_agent`: each task's
    env gets the planner attached and an :class:`~flip_rl.planners.oracle.OracleRecorder` (one env at a time:
    ``eval.workers`` must be 1). ``kwargs`` go to the closed loop (``suite``, ``tasks``, ``episodes``)."""
    check_one_worker(cfg.eval.workers, "eval.planner=oracle")
    agent = make_oracle_agent(cfg, policy_ckpt)
    planner = agent.planner
    suite = kwargs.get("suite") or cfg.env.suite

    def make_env(task_id: int, init_state_ids: list[int]):
        env = make_agent_env(
            cfg,
            suite,
            task_id,
            agent.policy.dims.image_size,
            cfg.eval.init_state_offset,
            init_state_ids,
            render=cfg.eval.render,
        )
        return attach_recorded(planner, env)

    try:
        return evaluate_closed_loop(
            cfg, policy_ckpt, None, out_dir=out_dir, agent=agent, make_env=make_env, **kwargs
        )
    finally:
        planner.close()


def cli_eval(args: argparse.Namespace) -> int:
    """``flip-rl eval MODULE``: the policy through :func:`evaluate_policy`, other modules as their trainer;
    ``eval value --rollouts DIR`` adds the ROC-AUC of the closed-loop rollouts below DIR
    (:mod:`flip_rl.evaluation.value_rollouts`)."""
    rollouts = getattr(args, "rollouts", None)
    if rollouts is not None and args.module != "value":
        raise InputError(f"--rollouts scores closed-loop episodes with the value module, not {args.module}")
    if args.module == "policy":
        return dispatch.cli_eval(args, evaluate=evaluate_policy)
    if rollouts is not None:
        scorer = rollout_scorer(rollouts)
        return dispatch.cli_eval(
            args, evaluate=functools.partial(value_trainer.evaluate, rollout_scores=scorer)
        )
    return dispatch.cli_eval(args)
