"""The world model's plans beside the oracle's, in the closed loop (``eval.compare_oracle``).

    comparison = OracleComparison(make_oracle_planner(cfg, agent.policy.dims))
    env = comparison.attach(make_agent_env(...))     # the oracle records the real env's steps
    agent.plan_hook = comparison                     # and plans at each of the agent's planning calls

At every planning call of an episode whose agent acts on world-model plans, the privileged
:class:`~flip_rl.planners.oracle.OraclePlanner` plans too, from the same state and query points, without
acting: the agent still executes the world-model plan's chunk, and nothing the agent samples changes (the
oracle draws from no RNG). Per call, the world-model plan's error against the oracle plan
(:func:`plan_errors`):

    ade_px          flow ADE (px): mean L2 over views, steps 1 .. L-1 and query points (step 0 is the query
                    points in both); ``ade_all`` of :func:`flip_rl.metrics.flow.flow_metrics`
    ade_moving_px   the same over the (point, step) pairs the oracle moves >= 1 px at that step
                    (``ade_moving``; None when it moves none)
    psnr_db         PSNR (dB, capped at 100) of the plan's frames vs the oracle's, all views
                    (:func:`flip_rl.metrics.video.psnr`); None for a plan without video

An episode's record in ``episodes.jsonl`` gets ``plan_vs_oracle`` (:meth:`OracleComparison.episode_record`):
those per call (``calls``) and their means; a row's are pooled over its planning calls
(:func:`pool_plan_errors`). With videos on, each frame shows the oracle plan beside the world-model plan
(:func:`~flip_rl.evaluation.closed_loop.episode_frames`). The oracle plans in this process for one env
(``eval.workers = 1``) and replays the task's scripted expert, which must be a
:class:`~flip_rl.envs.experts.plan_expert.PlanExpert`
(:func:`~flip_rl.planners.oracle.check_oracle_tasks`). Its planning time is taken out of the episode's
``seconds`` / ``env_seconds`` and recorded as ``compare_seconds`` (its per-step state records stay in).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from flip_rl.config import FlipConfig
from flip_rl.data.schema import PLAN_FLOW, PLAN_VIDEO, QUERY_POINTS
from flip_rl.metrics.flow import flow_metrics
from flip_rl.metrics.video import psnr
from flip_rl.planners.oracle import OraclePlanner, attach_recorded

MOVING_PX = 1.0  # an oracle (point, step) pair moving at least this far is "moving" (ade_moving_px)
ERROR_KEYS = ("ade_px", "ade_moving_px", "psnr_db")


def make_oracle_planner(cfg: FlipConfig, dims: Any) -> OraclePlanner:
    """The oracle planner for a policy of ``dims`` (its image size and plan horizon), the config's views and
    the annotation's tracking tolerances (``cfg.annotate``), anti-aliased as ``cfg.env.antialias``, continued as
    ``cfg.eval.oracle_continuation``."""
    return OraclePlanner(
        image_size=dims.image_size,
        views=cfg.env.views,
        horizon=dims.plan_horizon,
        depth_tolerance=cfg.annotate.depth_tolerance,
        depth_tolerance_rel=cfg.annotate.depth_tolerance_rel,
        antialias=cfg.env.antialias,
        continuation=cfg.eval.oracle_continuation,
    )


def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def plan_errors(
    flow: torch.Tensor,
    video: torch.Tensor | None,
    oracle_flow: torch.Tensor,
    oracle_video: torch.Tensor,
    moving_px: float = MOVING_PX,
) -> dict[str, float | None]:
    """``ade_px``, ``ade_moving_px`` and ``psnr_db`` (module docstring) of one plan — flow V×L×K×2 px, video
    L×V×3×H×W uint8 (or None) — against the oracle's of the same shapes; None where undefined."""
    metrics = flow_metrics(flow.detach().float().cpu(), oracle_flow.detach().float().cpu(), moving_px)
    out = {"ade_px": _finite(metrics["ade_all"]), "ade_moving_px": _finite(metrics["ade_moving"])}
    if video is None:
        out["psnr_db"] = None
    else:
        out["psnr_db"] = _finite(
            float(psnr(video.detach().cpu()[None], oracle_video.detach().cpu()[None])[0])
        )
    return out


def mean_errors(calls: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """``plans`` (the number of calls) and the mean of each of :data:`ERROR_KEYS` over the calls that have it
    (None when none does)."""
    calls = list(calls)
    out: dict[str, Any] = {"plans": len(calls)}
    for key in ERROR_KEYS:
        values = [c[key] for c in calls if c.get(key) is not None]
        out[key] = sum(values) / len(values) if values else None
    return out


def pool_plan_errors(episodes: Iterable[dict[str, Any]]) -> dict[str, Any] | None:
    """The per-call errors of every episode record holding ``plan_vs_oracle`` pooled (:func:`mean_errors`
    over all their calls) with ``episodes``, the number of such records; None when there is none."""
    compared = [r["plan_vs_oracle"] for r in episodes if r.get("plan_vs_oracle")]
    if not compared:
        return None
    return {"episodes": len(compared), **mean_errors(c for r in compared for c in r.get("calls", []))}


class OracleComparison:
    """The agent's ``plan_hook`` (:class:`~flip_rl.agents.agent.ActingAgent`) planning with ``oracle`` at each
    of the agent's planning calls and scoring the agent's plan against it (module docstring).

    ``oracle``: an :class:`~flip_rl.planners.oracle.OraclePlanner` (or a stand-in with its ``attach`` /
    ``observe`` / ``forward``); :meth:`attach` it to each env it plans for. ``calls`` holds this episode's
    per-call errors (:meth:`clear` before each episode), ``seconds`` the oracle's time in it."""

    def __init__(self, oracle: Any) -> None:
        self.oracle = oracle
        self.calls: list[dict[str, Any]] = []
        self.seconds = 0.0
        self._first_step: int | None = None  # the agent call index of the episode's first plan

    def attach(self, env: Any) -> Any:
        """``env`` with the oracle attached and recording its steps (:func:`~flip_rl.planners.oracle.attach_recorded`)."""
        return attach_recorded(self.oracle, env)

    def wrap_make_env(self, make_env: Callable[..., Any]) -> Callable[..., Any]:
        """``make_env`` whose envs are :meth:`attach` ed."""

        def make_compared_env(*args: Any, **kwargs: Any) -> Any:
            return self.attach(make_env(*args, **kwargs))

        return make_compared_env

    def clear(self) -> None:
        """Forget the calls and time so far (a new episode starts)."""
        self.calls, self.seconds, self._first_step = [], 0.0, None

    def __call__(self, model_td: TensorDictBase, step: int) -> dict[str, Any]:
        """Plan with the oracle for the first row of the agent's ``model_td`` (its query points, at the real
        env's current state), record the errors of the row's plan and return ``{"oracle": {"flow", "video"}}``
        (added to the agent's plan-log entry, for the episode video). ``step``: the agent's call index; a
        call's record holds the episode's step (the agent plans at each episode's first step)."""
        t0 = time.perf_counter()
        if self._first_step is None:
            self._first_step = int(step)
        query = model_td.get(QUERY_POINTS)[:1].detach().cpu()
        td = self.oracle(TensorDict({QUERY_POINTS: query}, batch_size=[1]))
        oracle_flow, oracle_video = td.get(PLAN_FLOW)[0].cpu(), td.get(PLAN_VIDEO)[0].cpu()
        video = model_td.get(PLAN_VIDEO, None)
        errors = plan_errors(
            model_td.get(PLAN_FLOW)[0], None if video is None else video[0], oracle_flow, oracle_video
        )
        self.calls.append({"step": int(step) - self._first_step, **errors})
        self.seconds += time.perf_counter() - t0
        return {"oracle": {"flow": oracle_flow, "video": oracle_video}}

    def episode_record(self) -> dict[str, Any]:
        """The episode's ``plan_vs_oracle``: :func:`mean_errors` of its calls, and the ``calls`` themselves."""
        return {**mean_errors(self.calls), "calls": [dict(c) for c in self.calls]}
