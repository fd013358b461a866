"""The action module of FLIP: a transformer CVAE that proposes flows (``FlowCVAE``), and its ablations.

Inputs (model-sample layout, :mod:`flip_rl.data.schema`):
    ("history", "pixels")  B×h×V×3×H×W uint8    image history; a view's h frames are stacked as 3h channels
    ("flow", "points")     B×V×L'×K×2 float32   only ``[:, :, 0]`` (the V×K query points, pixels) is read at
                                                 inference, so L' may be 1 (or the points B×V×K×2, e.g. the
                                                 world-model env's ("query", "points")); at training L' = L
    "language_embedding"   B×E float32 (or B×T×E tokens)

Outputs of ``forward`` (inference, z ~ N(0, I)):
    ("pred_flow", "points")     B×V×L×K×2   pixels; ``points[:, :, 0]`` = the query points
    ("pred_flow", "scale")      B×V×(L-1)×K pixels per step, >= 0
    ("pred_flow", "direction")  B×V×(L-1)×K×2 unit vectors (pixel space)
    ("pred_flow", "visible")    B×V×L×K bool, the point lies inside the image
with ``points[:, :, i+1] = points[:, :, i] + scale[:, :, i, :, None] · direction[:, :, i]`` (one delta per
future step; step 0 is the query grid itself).

Token layout (one model over all V views): V·K query tokens (Fourier features of the point, the history's
pixel colours at the point and the patch feature under it, bilinearly sampled, + a view code),
V·N image tokens (patches of the stacked history + 2-D sin-cos position + a view code), language token(s).
Encoder (training only): [CLS, flow tokens, image, language] → CLS → (mu, logvar) → z = mu + exp(logvar/2)·eps.
Decoder: [query, image, language, z] → per query point, per future step, a scale (softplus) and a direction
(normalised 2-vector). Auxiliary heads reconstruct the history patches from the decoder's image tokens and
the absolute flow coordinates from its query tokens.

Variants (``ActionConfig.variant``): ``cvae``; ``noaux`` (no auxiliary heads); ``abs`` (the decoder regresses
absolute normalised coordinates per step, the paper's Ours-ABS; scale/direction are derived from them);
``diffusion`` lives in :mod:`flip_rl.modules.action_diffusion`; what both share (keys, shapes, input checks,
the tokenizer, the ``PretrainedActionModule`` base and its loader) in :mod:`flip_rl.modules.action_base`,
whose names this module re-exports. Flow quantities inside the network are in
*flow units*: 1 unit = ``min(H, W) / (2 · flow_gain)`` pixels.

Keys: both action modules take ``in_keys`` (history pixels, query/flow points, language embedding) and
``out_keys`` (points, scale, direction, visible) in that order, like TorchRL modules. To feed the dynamics
module, build it with ``in_keys=[HISTORY_PIXELS, PRED_FLOW_POINTS, PRED_FLOW_VISIBLE, LANGUAGE_EMBEDDING]``
(or give this module ``out_keys=[FLOW_POINTS, ...]``): ``TensorDictSequential(action, dynamics, value)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers.utils.torch_utils import randn_tensor
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from flip_rl.config import ActionConfig
from flip_rl.data.schema import PRED_FLOW_DIRECTION, PRED_FLOW_POINTS, PRED_FLOW_SCALE, PRED_FLOW_VISIBLE
from flip_rl.errors import InputError
from flip_rl.modules.action_base import (
    IN_KEYS,
    OUT_KEYS,
    VARIANTS,
    ActionContext,
    ActionShapes,
    ActionTokenizer,
    FlowPrediction,
    GeneratorArg,
    PretrainedActionModule,
    action_module_class,
    check_action_inputs,
    flow_unit_px,
    rebuild_flow,
    visible_in_image,
    write_prediction,
)
from flip_rl.modules.action_diffusion import FlowDiffusion
from flip_rl.modules.blocks import Transformer, resolve_keys, with_keys

__all__ = [  # this module's names, and (re-exported) those of action_base and FlowDiffusion
    "IN_KEYS",
    "OUT_KEYS",
    "PRED_DIRECTION",
    "PRED_POINTS",
    "PRED_SCALE",
    "PRED_VISIBLE",
    "VARIANTS",
    "ActionContext",
    "ActionShapes",
    "ActionTokenizer",
    "FlowCVAE",
    "FlowDiffusion",
    "FlowPrediction",
    "GeneratorArg",
    "PretrainedActionModule",
    "action_module_class",
    "check_action_inputs",
    "flow_unit_px",
    "load_action_module",
    "make_action_module",
    "rebuild_flow",
    "reparameterize",
    "scale_direction_from_points",
    "visible_in_image",
    "write_prediction",
]

PRED_POINTS = PRED_FLOW_POINTS
PRED_SCALE = PRED_FLOW_SCALE
PRED_DIRECTION = PRED_FLOW_DIRECTION
PRED_VISIBLE = PRED_FLOW_VISIBLE


def reparameterize(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """z = mu + std · eps with std = exp(logvar / 2) (the official FLIP code squares this once too often)."""
    return mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)


def scale_direction_from_points(points: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step scale (>= 0) and unit direction of a flow B×V×L×K×2 (zero steps get direction (1, 0))."""
    delta = points[:, :, 1:] - points[:, :, :-1]
    scale = delta.norm(dim=-1)
    fallback = torch.zeros_like(delta)
    fallback[..., 0] = 1.0
    direction = torch.where((scale > eps).unsqueeze(-1), delta / scale.clamp_min(eps).unsqueeze(-1), fallback)
    return scale, direction


class FlowCVAE(PretrainedActionModule, TensorDictModuleBase):
    """Transformer CVAE over flows (variants ``cvae``, ``noaux``, ``abs``); see the module docstring.

    Args:
        cfg: the network settings. shapes: the data shapes it is built for.
        in_keys: history pixels, flow points (``[:, :, 0]`` read: the query points; or B×V×K×2 query points),
            language embedding.
        out_keys: predicted points, scale, direction, visibility (defaults ``("pred_flow", ...)``).
    """

    variants = ("cvae", "abs", "noaux")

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
            raise InputError(f"FlowCVAE: action.variant={cfg.variant!r}; expected cvae, abs or noaux")
        if shapes.horizon < 2:
            raise InputError(f"FlowCVAE: horizon L={shapes.horizon} must be >= 2")
        self.cfg, self.shapes = cfg, shapes
        self.in_keys = resolve_keys(in_keys, IN_KEYS, "FlowCVAE in_keys")
        self.out_keys = resolve_keys(out_keys, OUT_KEYS, "FlowCVAE out_keys")
        d, steps = cfg.hidden, shapes.horizon - 1
        self.tokenizer = ActionTokenizer(cfg, shapes)
        self.segment = nn.Parameter(torch.randn(5, d) * 0.02)  # query/flow, image, language, z, cls
        self.cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.encoder = Transformer(d, cfg.enc_layers, cfg.heads, cfg.mlp_ratio)
        self.to_posterior = nn.Linear(d, 2 * cfg.latent_dim)
        self.z_proj = nn.Linear(cfg.latent_dim, d)
        self.decoder = Transformer(d, cfg.dec_layers, cfg.heads, cfg.mlp_ratio)
        self.is_abs = cfg.variant == "abs"
        self.flow_head = nn.Linear(d, steps * (2 if self.is_abs else 3))
        if not self.is_abs:  # start near-static: softplus(bias) = scale_init_units
            with torch.no_grad():
                bias = self.flow_head.bias.view(steps, 3)
                bias[:, 0] = torch.log(torch.expm1(torch.tensor(cfg.scale_init_units)))
        self.has_aux = cfg.variant != "noaux"
        if self.has_aux:
            patch_dim = cfg.patch_size**2 * 3 * shapes.history
            self.aux_image_head = nn.Linear(d, patch_dim)
            self.aux_flow_head = None if self.is_abs else nn.Linear(d, steps * 2)
        nn.init.normal_(self.to_posterior.weight, std=0.02)  # posterior starts near the prior
        nn.init.zeros_(self.to_posterior.bias)

    def with_keys(
        self, in_keys: Sequence[NestedKey] | None = None, out_keys: Sequence[NestedKey] | None = None
    ) -> FlowCVAE:
        """The same network (shared parameters) reading ``in_keys`` / writing ``out_keys`` (None: unchanged)."""
        return with_keys(self, in_keys, out_keys)

    # -- pieces --------------------------------------------------------------------------------------
    def encode_context(self, td: TensorDictBase) -> ActionContext:
        """Embed history, query points and language (at ``in_keys``) once; decode many z with :meth:`decode`."""
        check_action_inputs(td, self.shapes, keys=self.in_keys)
        return self.tokenizer.context(td, self.in_keys)

    def posterior(self, ctx: ActionContext, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | flow, history, language): true flow B×V×L×K×2 px → (mu, logvar), each B×Z."""
        s = self.segment
        tokens = torch.cat(
            [
                self.cls.expand(ctx.batch_size, -1, -1) + s[4],
                self.tokenizer.flow_tokens(ctx, points) + s[0],
                ctx.image + s[1],
                ctx.language + s[2],
            ],
            dim=1,
        )
        mu, logvar = self.to_posterior(self.encoder(tokens)[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def decode_tokens(self, ctx: ActionContext, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoder outputs: query tokens B×(V·K)×D and image tokens B×(V·N)×D, for latents z B×Z."""
        if z.shape != (ctx.batch_size, self.cfg.latent_dim):
            raise InputError(
                f"FlowCVAE.decode: z must be {ctx.batch_size}×{self.cfg.latent_dim}, got {tuple(z.shape)}"
            )
        s = self.segment
        nq, ni = ctx.query.shape[1], ctx.image.shape[1]
        tokens = torch.cat(
            [ctx.query + s[0], ctx.image + s[1], ctx.language + s[2], self.z_proj(z).unsqueeze(1) + s[3]],
            dim=1,
        )
        out = self.decoder(tokens)
        return out[:, :nq], out[:, nq : nq + ni]

    def _per_point(self, x: torch.Tensor, ctx: ActionContext, channels: int) -> torch.Tensor:
        """B×(V·K)×(S·c) head output → B×V×S×K×c."""
        b, v, k = ctx.grid.shape[:3]
        return x.view(b, v, k, self.shapes.horizon - 1, channels).permute(0, 1, 3, 2, 4)

    def flow_from_tokens(self, ctx: ActionContext, query_out: torch.Tensor) -> FlowPrediction:
        """Decoder query tokens → the flow (points, scale, direction)."""
        unit = flow_unit_px(ctx.image_hw, self.cfg.flow_gain)
        if self.is_abs:
            hw = torch.tensor(
                [ctx.image_hw[1], ctx.image_hw[0]], dtype=query_out.dtype, device=query_out.device
            )
            coords = self._per_point(self.flow_head(query_out), ctx, 2)  # normalised [-1, 1] coordinates
            future = (coords + 1) * 0.5 * hw
            points = torch.cat([ctx.grid.unsqueeze(2), future], dim=2)
            scale, direction = scale_direction_from_points(points)
            return FlowPrediction(points, scale, direction)
        raw = self._per_point(self.flow_head(query_out), ctx, 3)
        scale = F.softplus(raw[..., 0]) * unit  # pixels, >= 0
        direction = F.normalize(raw[..., 1:], dim=-1, eps=1e-8)
        return FlowPrediction(rebuild_flow(ctx.grid, scale, direction), scale, direction)

    def aux_outputs(
        self, ctx: ActionContext, query_out: torch.Tensor, image_out: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Auxiliary reconstructions: ``patches`` B×(V·N)×P ([-1, 1]); ``points`` B×V×L×K×2 px (not abs)."""
        if not self.has_aux:
            return {}
        out = {"patches": self.aux_image_head(image_out)}
        if self.aux_flow_head is not None:
            unit = flow_unit_px(ctx.image_hw, self.cfg.flow_gain)
            rel = self._per_point(self.aux_flow_head(query_out), ctx, 2) * unit
            out["points"] = torch.cat([ctx.grid.unsqueeze(2), ctx.grid.unsqueeze(2) + rel], dim=2)
        return out

    def decode(self, ctx: ActionContext, z: torch.Tensor) -> FlowPrediction:
        """Flows for latents z (B×Z), one per context element."""
        query_out, _ = self.decode_tokens(ctx, z)
        return self.flow_from_tokens(ctx, query_out)

    def sample_prior(
        self, n: int, device: torch.device | str = "cpu", generator: GeneratorArg = None
    ) -> torch.Tensor:
        """n latents from N(0, I), n×Z; ``generator``: one, or n (latent i drawn from generator i)."""
        if isinstance(generator, Sequence):  # one per row (diffusers' convention)
            if len(generator) != n:
                raise InputError(f"sample_prior: {len(generator)} generators for {n} latents")
            return randn_tensor(
                (n, self.cfg.latent_dim), generator=list(generator), device=torch.device(device)
            )
        return torch.randn(n, self.cfg.latent_dim, generator=generator, device=device)

    # -- TensorDict interface ------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        """Inference: one flow per element with z ~ N(0, I); writes the ``pred_flow`` keys."""
        ctx = self.encode_context(tensordict)
        z = self.sample_prior(ctx.batch_size, ctx.image.device, generator)
        return write_prediction(tensordict, self.decode(ctx, z), self.out_keys, ctx.image_hw)

    @torch.no_grad()
    def generate(
        self, tensordict: TensorDictBase, num_samples: int, generator: GeneratorArg = None
    ) -> torch.Tensor:
        """``num_samples`` flows per element, B×N×V×L×K×2 px, decoded in one batched call of B·N latents.

        ``generator``: one, or B·N (row-major: element b, sample n → b·N + n), one per latent, so an
        element's flows do not depend on the elements beside it.
        """
        if num_samples < 1:
            raise InputError(f"generate: num_samples must be >= 1, got {num_samples}")
        ctx = self.encode_context(tensordict).repeat(num_samples)
        z = self.sample_prior(ctx.batch_size, ctx.image.device, generator)
        points = self.decode(ctx, z).points
        return points.view(-1, num_samples, *points.shape[1:])


def make_action_module(
    cfg: ActionConfig,
    shapes: ActionShapes,
    *,
    in_keys: Sequence[NestedKey] | None = None,
    out_keys: Sequence[NestedKey] | None = None,
) -> TensorDictModuleBase:
    """The action module of ``cfg.variant``: :class:`FlowCVAE` (cvae, abs, noaux) or :class:`FlowDiffusion`
    (diffusion), the class :func:`~flip_rl.modules.action_base.action_module_class` names."""
    return action_module_class(cfg.variant)(cfg, shapes, in_keys=in_keys, out_keys=out_keys)


def load_action_module(ckpt: str | Path, device: str | torch.device = "cpu") -> TensorDictModuleBase:
    """The action module of a checkpoint (a run dir, its ``ckpt/`` or one ``step_*`` dir: its EMA weights) or
    of a pretrained directory, of the saved variant, in eval mode (:meth:`PretrainedActionModule.from_pretrained`)."""
    return PretrainedActionModule.from_pretrained(ckpt, device)
