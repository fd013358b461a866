"""A random acting agent: an untrained diffusion policy behind :class:`~flip_rl.agents.agent.ActingAgent`,
for timing the acting path (env steps, closed-loop evaluation) without a checkpoint.

    agent = random_dp_agent(load_config("tiny"))
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from flip_rl.agents.agent import ActingAgent
from flip_rl.data.spec import DataSpec
from flip_rl.envs.observations import PROPRIO_DIM
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims


def random_dp_agent(cfg: Any, embedding_dim: int = 384, seed: int = 0) -> ActingAgent:
    """An untrained ``dp`` agent of ``cfg.policy`` (random weights, zero language embedding), for timing the
    acting path without a checkpoint; shapes from ``cfg`` (``data.history``, ``env.views`` / ``image_size``)."""
    pcfg = dataclasses.replace(cfg.policy, variant="dp")
    spec = DataSpec(  # the store `flip-rl annotate` would write from cfg's env and annotate settings
        image_size=cfg.env.image_size,
        views=len(cfg.env.views),
        history=cfg.data.history,
        horizon=cfg.annotate.horizon,
        grid=cfg.annotate.grid,
        num_points=cfg.annotate.grid**2,
        embedding_dim=embedding_dim,
        proprio_dim=PROPRIO_DIM,
        view_names=tuple(cfg.env.views),
    )
    dims = PolicyDims.from_spec(spec)
    torch.manual_seed(seed)
    policy = PlanConditionedDiffusionPolicy(pcfg, dims).eval()
    return ActingAgent(
        policy, None, n_action_steps=pcfg.n_action_steps, language_embedding=torch.zeros(embedding_dim)
    )


__all__ = ["random_dp_agent"]
