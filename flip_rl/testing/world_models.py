"""A random world model: real action / dynamics / value modules of a config's sizes, untrained, bundled for
planning, so planner tests and benchmarks run the real code paths without checkpoints.

    shapes = WorldShapes(history=2, views=1, image_size=32, horizon=4, num_points=16, embedding_dim=16)
    wm = random_world_model(shapes, load_config("tiny"))
    env = make_world_model_env(wm, shapes)  # flip_rl.planners.factory
"""

from __future__ import annotations

import dataclasses

import torch

from flip_rl.config import FlipConfig
from flip_rl.modules.action import ActionShapes, make_action_module
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.dynamics import build_dynamics_module
from flip_rl.modules.value import build_value_module
from flip_rl.planners.factory import WorldShapes, bundle
from flip_rl.planners.world_model import FlipWorldModel


def random_world_model(shapes: WorldShapes, cfg: FlipConfig | None = None, seed: int = 0) -> FlipWorldModel:
    """Real action / dynamics / value modules of the config's sizes, randomly initialised (benchmarks, tests)."""
    cfg = cfg if cfg is not None else FlipConfig()
    torch.manual_seed(seed)
    action = make_action_module(
        cfg.action,
        ActionShapes(shapes.history, shapes.horizon, shapes.views, shapes.embedding_dim, shapes.image_size),
    )
    autoencoder = LatentAutoencoder(cfg.autoencoder, shapes.image_size)
    dynamics = build_dynamics_module(cfg.dynamics, autoencoder, dataclasses.asdict(shapes))
    value = build_value_module(cfg.value, shapes.image_size, shapes.embedding_dim)
    return bundle(action.eval(), dynamics.eval(), value.eval(), cfg.planner)


__all__ = ["random_world_model"]
