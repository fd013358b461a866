"""Factories: the world model from trained checkpoints, and its env (random modules for tests and benchmarks:
:func:`flip_rl.testing.world_models.random_world_model`).

shapes = WorldShapes.from_spec(DataSpec.from_store(store, history=cfg.data.history))
wm = load_world_model("runs/tiny", cfg.planner)          # <dir>/action, <dir>/dynamics, <dir>/value
env = make_world_model_env(wm, shapes)
planner = BeamSearchPlanner(env, cfg.planner)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase

from flip_rl.config import PlannerConfig
from flip_rl.data.spec import DataSpec
from flip_rl.errors import InputError
from flip_rl.modules.action import load_action_module
from flip_rl.modules.dynamics import load_dynamics_module
from flip_rl.modules.value import load_value_module
from flip_rl.planners.world_model import FlipWorldModel
from flip_rl.planners.world_model_env import FlipWorldModelEnv

MODULE_NAMES = ("action", "dynamics", "value")


@dataclass(frozen=True)
class WorldShapes:
    """Data shapes of a world model: h, V, H (= W), L, K (points per view), E."""

    history: int
    views: int
    image_size: int
    horizon: int
    num_points: int
    embedding_dim: int

    @classmethod
    def from_spec(cls, spec: DataSpec) -> WorldShapes:
        """The world model's view of a store's :class:`~flip_rl.data.spec.DataSpec`."""
        return cls(
            spec.history, spec.views, spec.image_size, spec.horizon, spec.num_points, spec.embedding_dim
        )


def _module_dir(ckpt_dir: Path, name: str) -> Path:
    path = ckpt_dir / name
    if not path.exists():
        raise InputError(
            f"--ckpt-dir {ckpt_dir}: no {name}/ checkpoint folder (expected {ckpt_dir}/{{action,dynamics,value}}, "
            f"as `flip-rl train {name}` writes)"
        )
    return path


def load_world_model(
    ckpt_dir: str | Path, cfg: PlannerConfig | None = None, device: str | torch.device = "cpu"
) -> FlipWorldModel:
    """The EMA modules of ``ckpt_dir/{action,dynamics,value}`` bundled for planning."""
    ckpt_dir = Path(ckpt_dir)
    cfg = cfg if cfg is not None else PlannerConfig()
    dirs = {name: _module_dir(ckpt_dir, name) for name in MODULE_NAMES}  # all present before loading any
    action = load_action_module(dirs["action"], device)
    dynamics = load_dynamics_module(dirs["dynamics"], device)
    value = load_value_module(dirs["value"], device)
    return bundle(action, dynamics, value, cfg)


def bundle(action, dynamics, value, cfg: PlannerConfig) -> FlipWorldModel:
    """Bundle three modules with the planner's sampling / speed settings (the modules are not changed)."""
    return FlipWorldModel(
        action,
        dynamics,
        value,
        num_inference_steps=cfg.num_inference_steps,
        sampler=cfg.sampler,
        amp_dtype=cfg.amp_dtype,
        compile=cfg.compile,
    )


def make_world_model_env(
    world_model: FlipWorldModel,
    shapes: WorldShapes,
    seed: int = 0,
    *,
    start: TensorDictBase | None = None,
    batch_size: int | Sequence[int] | None = None,
) -> FlipWorldModelEnv:
    """The TorchRL env of a world model for data of ``shapes``; ``start``: the observation ``reset()`` starts
    from when given none (history pixels + language embedding), ``batch_size``: a batched env."""
    return FlipWorldModelEnv(
        world_model,
        **dataclasses.asdict(shapes),
        device=world_model.device,
        seed=seed,
        start=start,
        batch_size=batch_size,
    )
