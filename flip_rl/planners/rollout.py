"""Plain autoregressive rollout of the world model: one action-module flow per step, no search.

``FlowSamplingPolicy`` is a TorchRL policy for :class:`FlipWorldModelEnv`: it samples one flow per row
from the action module and writes the dynamics seed of that step, with the planner's seed scheme, so a
rollout equals planning with B = A = 1 (``tests/planners/test_beam_search.py``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.planners.seeds import ACTION_STREAM, DYNAMICS_STREAM, PlanSeeds
from flip_rl.planners.world_model import generators_from_seeds
from flip_rl.planners.world_model_env import QUERY_POINTS, SEED, FlipWorldModelEnv


class FlowSamplingPolicy(TensorDictModuleBase):
    """Samples one flow per row from the action module (the step counter advances per call)."""

    def __init__(self, env: FlipWorldModelEnv, seed: int = 0, call: int = 0) -> None:
        super().__init__()
        self.env = env
        self.in_keys = [HISTORY_PIXELS, QUERY_POINTS, LANGUAGE_EMBEDDING]
        self.out_keys = [env.flow_key, SEED]
        self.seeds = PlanSeeds(seed)
        self.call = call
        self.step = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        wm = self.env.world_model
        flat = tensordict.reshape(-1)
        rows = flat.shape[0]
        gens = generators_from_seeds(
            self.seeds.candidates(self.call, self.step, rows, 1, ACTION_STREAM), wm.device
        )
        flows = wm.propose(
            flat.get(HISTORY_PIXELS), flat.get(QUERY_POINTS), flat.get(LANGUAGE_EMBEDDING), 1, gens
        )[:, 0]
        seeds = self.seeds.candidates(self.call, self.step, rows, 1, DYNAMICS_STREAM)[:, 0]
        self.step += 1
        tensordict.set(self.env.flow_key, flows.reshape(*tensordict.batch_size, *flows.shape[1:]))
        tensordict.set(SEED, seeds.to(flows.device).reshape(tensordict.batch_size))
        return tensordict


@torch.no_grad()
def autoregressive_rollout(
    env: FlipWorldModelEnv, start: TensorDictBase, steps: int, seed: int = 0
) -> TensorDictBase:
    """Roll the world model out for ``steps`` steps from ``start`` (observations) → TensorDict [*B, steps]."""
    policy = FlowSamplingPolicy(env, seed=seed)
    return env.rollout(steps, policy, tensordict=env.reset(start.clone()), auto_reset=False)
