"""The diffusion-policy loss: denoising error of normalised action chunks, masked to labelled steps.

For a batch with actions B×Ta×7 (env units) and ``action_mask`` B×Ta: normalise to [-1, 1], draw
timesteps t ~ U{0..T-1} and noise ε, noise the chunk with the DDPM schedule, and regress the policy's
output onto ε (or the clean chunk / v, by ``prediction_type``). Steps whose mask is False (action-free
videos, padded tails) are set to 0 before noising and excluded from the mean, so they carry no signal.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from flip_rl.data.schema import ACTION, ACTION_MASK
from flip_rl.errors import InputError
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy


class PolicyDiffusionLoss(LossModule):
    """``loss_diffusion``: masked mean squared error of the denoiser's prediction (normalised units).

    Metrics (no ``loss_`` prefix): ``labelled_fraction`` (share of action steps that count).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys: ``action`` (B×Ta×A, env units) and ``action_mask`` (B×Ta bool)."""

        action: NestedKey = ACTION
        action_mask: NestedKey = ACTION_MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, policy: PlanConditionedDiffusionPolicy):
        super().__init__()
        self.policy = policy

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase, generator: torch.Generator | None = None) -> TensorDict:
        policy = self.policy
        action = tensordict.get(self.tensor_keys.action)
        b = action.shape[0]
        expected = (b, policy.dims.action_horizon, policy.dims.action_dim)
        if tuple(action.shape) != expected:
            raise InputError(
                f"{self.tensor_keys.action}: expected shape {expected}, got {tuple(action.shape)}"
            )
        mask = tensordict.get(self.tensor_keys.action_mask, None)
        if mask is None:
            mask = torch.ones(action.shape[:2], dtype=torch.bool, device=action.device)
        mask = mask.bool()
        x0 = policy.normalizer.normalize(action.float())
        x0 = torch.where(mask[..., None], x0, torch.zeros_like(x0))
        sched = policy.train_scheduler
        t = torch.randint(0, sched.config.num_train_timesteps, (b,), generator=generator).to(action.device)
        noise = torch.randn(x0.shape, generator=generator).to(action.device)
        noisy = sched.add_noise(x0, noise, t)
        pred = policy.predict(tensordict, noisy, t, augment=self.training, generator=generator)
        kind = sched.config.prediction_type
        if kind == "epsilon":
            target = noise
        elif kind == "sample":
            target = x0
        elif kind == "v_prediction":
            target = sched.get_velocity(x0, noise, t)
        else:
            raise InputError(f"policy.prediction_type={kind!r}; expected epsilon | sample | v_prediction")
        err = (pred - target).pow(2).mean(-1)  # B×Ta
        weight = mask.float()
        loss = (err * weight).sum() / weight.sum().clamp_min(1.0)
        return TensorDict(
            {"loss_diffusion": loss, "labelled_fraction": weight.mean().detach()}, batch_size=[]
        )
