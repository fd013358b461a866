"""A random acting agent: an untrained diffusion policy behind :class:`~flip_rl.agents.agent.ActingAgent`,
for timing the acting path (env steps, closed-loop evaluation) without a checkpoint.

    agent = random_dp_agent(load_config("tiny"))
    agent = random_agent(load_config("tiny"), "fv")   # + the beam-search planner over a random world model
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from flip_rl.agents.agent import ActingAgent
from flip_rl.data.spec import DataSpec
from flip_rl.envs.observations import PROPRIO_DIM
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
from flip_rl.planners.beam_search import BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes, make_world_model_env
from flip_rl.testing.world_models import random_world_model


def random_dp_agent(cfg: Any, embedding_dim: int = 384, seed: int = 0) -> ActingAgent:
    """An untrained ``dp`` agent of ``cfg.policy`` (random weights, zero language embedding), for timing the
    acting path without a checkpoint; shapes from ``cfg`` (``data.history``, ``env.views`` / ``image_size``)."""
    return random_agent(cfg, "dp", embedding_dim, seed)


def random_agent(cfg: Any, variant: str = "dp", embedding_dim: int = 384, seed: int = 0) -> ActingAgent:
    """An untrained agent of ``cfg.policy`` with ``variant`` (dp, f, v, fv; random weights, zero language
    embedding); a variant that plans gets ``cfg.planner``'s beam search over a random world model of the
    config's sizes (:func:`~flip_rl.testing.world_models.random_world_model`). For timing, not acting well:
    the policy's zero-initialised output layer holds the arm still."""
    pcfg = dataclasses.replace(cfg.policy, variant=variant)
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
    planner = None
    if policy.network.use_flow or policy.network.use_video:
        shapes = WorldShapes.from_spec(spec)
        world_model = random_world_model(shapes, cfg, seed=seed)
        planner = BeamSearchPlanner(make_world_model_env(world_model, shapes, seed=cfg.seed), cfg.planner)
    return ActingAgent(
        policy, planner, n_action_steps=pcfg.n_action_steps, language_embedding=torch.zeros(embedding_dim)
    )


__all__ = ["random_agent", "random_dp_agent"]
