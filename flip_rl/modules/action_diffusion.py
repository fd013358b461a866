"""The diffusion variant of the action module (the FLIP appendix's comparison): ``FlowDiffusion``.

Same tokens and trunk as :class:`~flip_rl.modules.action.FlowCVAE`'s decoder, but instead of a latent z the
decoder sees a diffusion-timestep token and, added to each query token, the noisy per-step *scale/direction
sequence* of its point; it predicts the noise (epsilon). The clean sample of a point is, per future step,
``[scale / unit, dx, dy]`` (scale in flow units, (dx, dy) its unit direction, (0, 0) for steps shorter than
``direction_min_px``): V×(L-1)×K×3 per element. Training noise: diffusers' ``DDPMScheduler``; sampling:
``DDIMScheduler`` (or DDPM) with ``diffusion_inference_steps`` steps. Decoded scale = relu(sample[0]) · unit,
direction = the normalised (dx, dy). Same TensorDict interface (``forward``, ``generate``) as FlowCVAE.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from flip_rl.config import ActionConfig
from flip_rl.errors import InputError
from flip_rl.modules.action_base import (
    IN_KEYS,
    OUT_KEYS,
    ActionContext,
    ActionShapes,
    ActionTokenizer,
    FlowPrediction,
    PretrainedActionModule,
    check_action_inputs,
    flow_unit_px,
    rebuild_flow,
    write_prediction,
)
from flip_rl.modules.blocks import Mlp, Transformer, resolve_keys, sincos_embed_1d, with_keys

SAMPLE_CHANNELS = 3  # scale, dx, dy


def flow_to_sample(points: torch.Tensor, unit_px: float, min_px: float) -> torch.Tensor:
    """Flow B×V×L×K×2 px → the clean diffusion sample B×V×(L-1)×K×3 ([scale in flow units, dx, dy])."""
    delta = points[:, :, 1:] - points[:, :, :-1]
    length = delta.norm(dim=-1, keepdim=True)
    direction = torch.where(length > min_px, delta / length.clamp_min(1e-6), torch.zeros_like(delta))
    return torch.cat([length / unit_px, direction], dim=-1)


def sample_to_flow(sample: torch.Tensor, grid: torch.Tensor, unit_px: float) -> FlowPrediction:
    """Diffusion sample B×V×(L-1)×K×3 → the flow; scales clipped at 0, directions normalised."""
    scale = F.relu(sample[..., 0]) * unit_px
    raw = sample[..., 1:]
    fallback = torch.zeros_like(raw)
    fallback[..., 0] = 1.0
    norm = raw.norm(dim=-1, keepdim=True)
    direction = torch.where(norm > 1e-6, raw / norm.clamp_min(1e-6), fallback)
    return FlowPrediction(rebuild_flow(grid, scale, direction), scale, direction)


class FlowDiffusion(PretrainedActionModule, TensorDictModuleBase):
    """Denoising action module over scale/direction sequences; see the module docstring.

    ``in_keys`` / ``out_keys`` as :class:`~flip_rl.modules.action.FlowCVAE`'s.
    """

    variants = ("diffusion",)

    def __init__(
        self,
        cfg: ActionConfig,
        shapes: ActionShapes,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        super().__init__()
        if cfg.variant not in self.variants:
            raise InputError(f"FlowDiffusion: action.variant={cfg.variant!r}; expected 'diffusion'")
        if cfg.diffusion_scheduler not in ("ddim", "ddpm"):
            raise InputError(f"action.diffusion_scheduler={cfg.diffusion_scheduler!r}; expected ddim or ddpm")
        if shapes.horizon < 2:
            raise InputError(f"FlowDiffusion: horizon L={shapes.horizon} must be >= 2")
        self.cfg, self.shapes = cfg, shapes
        self.in_keys = resolve_keys(in_keys, IN_KEYS, "FlowDiffusion in_keys")
        self.out_keys = resolve_keys(out_keys, OUT_KEYS, "FlowDiffusion out_keys")
        d, steps = cfg.hidden, shapes.horizon - 1
        self.tokenizer = ActionTokenizer(cfg, shapes)
        self.segment = nn.Parameter(torch.randn(4, d) * 0.02)  # query, image, language, timestep
        self.sample_proj = nn.Linear(steps * SAMPLE_CHANNELS, d)
        self.time_mlp = Mlp(d, 1.0)
        self.decoder = Transformer(d, cfg.dec_layers, cfg.heads, cfg.mlp_ratio)
        self.eps_head = nn.Linear(d, steps * SAMPLE_CHANNELS)
        self.aux_image_head = nn.Linear(d, cfg.patch_size**2 * 3 * shapes.history)
        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=cfg.diffusion_train_steps,
            beta_schedule=cfg.diffusion_beta_schedule,
            prediction_type="epsilon",
            clip_sample=False,
        )

    def with_keys(
        self, in_keys: Sequence[NestedKey] | None = None, out_keys: Sequence[NestedKey] | None = None
    ) -> FlowDiffusion:
        """The same network (shared parameters) reading ``in_keys`` / writing ``out_keys`` (None: unchanged)."""
        return with_keys(self, in_keys, out_keys)

    def encode_context(self, td: TensorDictBase) -> ActionContext:
        check_action_inputs(td, self.shapes, keys=self.in_keys)
        return self.tokenizer.context(td, self.in_keys)

    def unit_px(self, ctx: ActionContext) -> float:
        return flow_unit_px(ctx.image_hw, self.cfg.flow_gain)

    def denoise(
        self, ctx: ActionContext, noisy: torch.Tensor, timesteps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted noise B×V×(L-1)×K×3 and decoder image tokens B×(V·N)×D for noisy samples at timesteps (B)."""
        b, v, s, k, c = noisy.shape
        seg = self.segment
        x = noisy.permute(0, 1, 3, 2, 4).reshape(b, v * k, s * c)
        t_tok = self.time_mlp(sincos_embed_1d(timesteps.float(), self.cfg.hidden)).unsqueeze(1)
        tokens = torch.cat(
            [
                ctx.query + self.sample_proj(x) + seg[0],
                ctx.image + seg[1],
                ctx.language + seg[2],
                t_tok + seg[3],
            ],
            dim=1,
        )
        out = self.decoder(tokens)
        nq, ni = ctx.query.shape[1], ctx.image.shape[1]
        eps = self.eps_head(out[:, :nq]).view(b, v, k, s, c).permute(0, 1, 3, 2, 4)
        return eps, out[:, nq : nq + ni]

    def _inference_scheduler(self) -> DDIMScheduler | DDPMScheduler:
        cls = DDIMScheduler if self.cfg.diffusion_scheduler == "ddim" else DDPMScheduler
        sched = cls.from_config(self.noise_scheduler.config)
        sched.set_timesteps(self.cfg.diffusion_inference_steps)
        return sched

    @torch.no_grad()
    def sample(self, ctx: ActionContext, generator: torch.Generator | None = None) -> FlowPrediction:
        """One flow per context element, by reverse diffusion from Gaussian noise."""
        b, v, k = ctx.grid.shape[:3]
        x = torch.randn(
            b, v, self.shapes.horizon - 1, k, SAMPLE_CHANNELS, generator=generator, device=ctx.image.device
        )
        sched = self._inference_scheduler()
        for t in sched.timesteps:
            eps, _ = self.denoise(ctx, x, torch.full((b,), int(t), device=x.device))
            x = sched.step(eps, t, x, generator=generator).prev_sample
        return sample_to_flow(x, ctx.grid, self.unit_px(ctx))

    def forward(self, tensordict: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        """Inference: one sampled flow per element; writes the ``pred_flow`` keys."""
        ctx = self.encode_context(tensordict)
        return write_prediction(tensordict, self.sample(ctx, generator), self.out_keys, ctx.image_hw)

    @torch.no_grad()
    def generate(
        self,
        tensordict: TensorDictBase,
        num_samples: int,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """``num_samples`` flows per element, B×N×V×L×K×2 px, denoised together as one batch of B·N.

        ``generator``: one, or a list (B·N, one per row, as the planner passes them): the first of a list
        draws the noise of all rows, so here an element's flows do depend on the elements beside it.
        """
        if num_samples < 1:
            raise InputError(f"generate: num_samples must be >= 1, got {num_samples}")
        if isinstance(generator, Sequence):
            generator = generator[0] if len(generator) else None
        ctx = self.encode_context(tensordict).repeat(num_samples)
        points = self.sample(ctx, generator).points
        return points.view(-1, num_samples, *points.shape[1:])
