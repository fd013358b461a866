"""The dynamics module's diffusion loss (DDPM training with a diffusers noise scheduler).

Per sample (views folded into the batch): the first L future frames are encoded to latents x0, a
timestep t ~ U{0..T-1} and noise ε drawn, x_t = scheduler.add_noise(x0, ε, t); the history latents are
passed clean. With ``residual`` the diffused x0 is the future latents minus the last history latent, with
``flow_warp="residual"`` minus the last history latent warped by the flow (the network also reads that warp
with ``flow_warp="condition"``; rows whose flow is dropped get the unwarped last latent, as both base and
input). The network predicts ε, v or x0 (``prediction_type``); ``loss_diffusion`` is the MSE to that target
over the future latents only. With ``learn_sigma`` a DiT-style ``loss_vlb`` trains the
interpolated log-variance (the mean is stopped). Flow and language are dropped together with
probability ``cond_drop_prob`` for classifier-free guidance. Sampling lives on the module
(:meth:`flip_rl.modules.dynamics.FlowConditionedVideoDiT.generate`: DDIM / DPM-Solver on the mean, or
ancestral DDPM with the learned variance).

Batches may carry precomputed latents (``("history","latents")`` B×h×V×C×h×w and
``("future","latents")`` B×F×V×C×h×w); otherwise pixels are encoded here without gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from diffusers import DDPMScheduler
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from flip_rl.config import DynamicsConfig
from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    FUTURE_PIXELS,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
)
from flip_rl.errors import InputError
from flip_rl.modules.dynamics import (
    FUTURE_LATENTS,
    HISTORY_LATENTS,
    FlowConditionedVideoDiT,
    fold_views,
)

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")


def make_noise_scheduler(cfg: DynamicsConfig) -> DDPMScheduler:
    """The DDPM training scheduler (same betas as :func:`flip_rl.modules.dynamics.make_sampling_scheduler`)."""
    if cfg.prediction_type not in PREDICTION_TYPES:
        raise InputError(
            f"dynamics.prediction_type={cfg.prediction_type!r}; expected one of {PREDICTION_TYPES}"
        )
    return DDPMScheduler(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        prediction_type=cfg.prediction_type,
        clip_sample=False,
        variance_type="learned_range" if cfg.learn_sigma else "fixed_small",
    )


def _bcast(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return v.reshape(-1, *([1] * (like.dim() - 1)))


class DynamicsLoss(LossModule):
    """Diffusion loss of :class:`FlowConditionedVideoDiT` → TensorDict(loss_diffusion[, loss_vlb], t_mean)."""

    @dataclass
    class _AcceptedKeys:
        history_pixels: NestedKey = HISTORY_PIXELS
        future_pixels: NestedKey = FUTURE_PIXELS
        history_latents: NestedKey = HISTORY_LATENTS
        future_latents: NestedKey = FUTURE_LATENTS
        flow_points: NestedKey = FLOW_POINTS
        flow_visible: NestedKey = FLOW_VISIBLE
        language: NestedKey = LANGUAGE_EMBEDDING

    default_keys = _AcceptedKeys

    def __init__(self, dynamics: FlowConditionedVideoDiT, cfg: DynamicsConfig):
        super().__init__()
        self.dynamics = dynamics
        self.cfg = cfg
        self.noise_scheduler = make_noise_scheduler(cfg)
        a_bar = self.noise_scheduler.alphas_cumprod.double()
        a_prev = torch.cat([torch.ones(1, dtype=a_bar.dtype), a_bar[:-1]])
        beta = 1 - a_bar / a_prev
        post_var = beta * (1 - a_prev) / (1 - a_bar)
        self.register_buffer("alphas_cumprod", a_bar.float(), persistent=False)
        self.register_buffer("log_beta", beta.clamp_min(1e-20).log().float(), persistent=False)
        self.register_buffer(
            "post_log_var", torch.cat([post_var[1:2], post_var[1:]]).log().float(), persistent=False
        )
        self.register_buffer("post_coef_x0", (beta * a_prev.sqrt() / (1 - a_bar)).float(), persistent=False)
        self.register_buffer(
            "post_coef_xt", ((1 - a_prev) * (1 - beta).sqrt() / (1 - a_bar)).float(), persistent=False
        )

    def _latents(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        g = self.dynamics.generator
        keys = self.tensor_keys
        hist = td.get(keys.history_latents, None)
        if hist is None:
            hist = g.encode_history(td.get(keys.history_pixels))
        fut = td.get(keys.future_latents, None)
        if fut is None:
            pixels = td.get(keys.future_pixels)
            if pixels.dim() != 6 or pixels.shape[1] < g.horizon:
                raise InputError(
                    f"{keys.future_pixels}: expected B×F×V×3×H×W with F >= {g.horizon}, got {tuple(pixels.shape)}"
                )
            fut = g.autoencoder.encode_frames(pixels[:, : g.horizon])
        if fut.shape[1] < g.horizon:
            raise InputError(f"{keys.future_latents}: {fut.shape[1]} frames, need {g.horizon}")
        return hist.float(), fut[:, : g.horizon].float()

    def predicted_x0(self, out: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = _bcast(self.alphas_cumprod[t], x_t)
        if self.cfg.prediction_type == "epsilon":
            return (x_t - (1 - a).sqrt() * out) / a.sqrt()
        if self.cfg.prediction_type == "v_prediction":
            return a.sqrt() * x_t - (1 - a).sqrt() * out
        return out

    def vlb(self, mean_out: torch.Tensor, var_out: torch.Tensor, x0, x_t, t) -> torch.Tensor:
        """DiT's variational bound term in bits per dimension, mean over the batch (mean prediction stopped)."""
        x0_pred = self.predicted_x0(mean_out.detach(), x_t, t)
        c0, ct = _bcast(self.post_coef_x0[t], x_t), _bcast(self.post_coef_xt[t], x_t)
        true_mean, model_mean = c0 * x0 + ct * x_t, c0 * x0_pred + ct * x_t
        true_log_var = _bcast(self.post_log_var[t], x_t)
        frac = (var_out + 1) / 2
        model_log_var = frac * _bcast(self.log_beta[t], x_t) + (1 - frac) * true_log_var
        kl = 0.5 * (
            -1.0
            + model_log_var
            - true_log_var
            + (true_log_var - model_log_var).exp()
            + (true_mean - model_mean) ** 2 * (-model_log_var).exp()
        )
        nll = 0.5 * (math.log(2 * math.pi) + model_log_var + (x0 - model_mean) ** 2 * (-model_log_var).exp())
        per = torch.where(_bcast(t == 0, x_t), nll, kl).flatten(1).mean(1) / math.log(2.0)
        return per.mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        g = self.dynamics.generator
        keys = self.tensor_keys
        hist, fut = self._latents(tensordict)
        b, views = hist.shape[0], g.views
        x0 = fold_views(fut)
        hist = fold_views(hist)
        n = x0.shape[0]
        device = x0.device
        t = torch.randint(0, self.cfg.num_train_timesteps, (n,), device=device)
        noise = torch.randn_like(x0)
        lang = tensordict.get(keys.language).float().repeat_interleave(views, dim=0)
        points = visible = None
        if g.denoiser.flow is not None:
            p, v = g.check_flow(tensordict.get(keys.flow_points), tensordict.get(keys.flow_visible), b)
            points, visible = fold_views(p, time_dim=False), fold_views(v, time_dim=False)
        drop = None
        if self.training and self.cfg.cond_drop_prob > 0:
            drop = torch.rand(n, device=device) < self.cfg.cond_drop_prob
        warped = None
        if g.denoiser.flow_warp != "none":
            warped = g.denoiser.warp_last_frame(hist, points, visible, drop)
        base = g.diffusion_base(hist, warped)
        if base is not None:
            x0 = x0 - base
        x_t = self.noise_scheduler.add_noise(x0, noise, t)
        if self.cfg.prediction_type == "epsilon":
            target = noise
        elif self.cfg.prediction_type == "v_prediction":
            target = self.noise_scheduler.get_velocity(x0, noise, t)
        else:
            target = x0
        out = g.denoiser(x_t, hist, t, lang, g.view_index(b, device), points, visible, drop, warped=warped)
        c = x0.shape[2]
        mean_out = out[:, :, :c]
        losses = {"loss_diffusion": ((mean_out - target) ** 2).mean(), "t_mean": t.float().mean()}
        if self.cfg.learn_sigma:
            losses["loss_vlb"] = self.vlb(mean_out, out[:, :, c:], x0, x_t, t) * (
                self.cfg.num_train_timesteps / 1000.0
            )
        return TensorDict(losses, batch_size=[])
