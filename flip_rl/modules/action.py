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
``diffusion`` lives in :mod:`flip_rl.modules.action_diffusion`. Flow quantities inside the network are in
*flow units*: 1 unit = ``min(H, W) / (2 · flow_gain)`` pixels.

Keys: both action modules take ``in_keys`` (history pixels, query/flow points, language embedding) and
``out_keys`` (points, scale, direction, visible) in that order, like TorchRL modules. To feed the dynamics
module, build it with ``in_keys=[HISTORY_PIXELS, PRED_FLOW_POINTS, PRED_FLOW_VISIBLE, LANGUAGE_EMBEDDING]``
(or give this module ``out_keys=[FLOW_POINTS, ...]``): ``TensorDictSequential(action, dynamics, value)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from diffusers.utils.torch_utils import randn_tensor
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from flip_rl.checkpoint import CheckpointError
from flip_rl.config import ActionConfig, config_from_dict
from flip_rl.data.schema import (
    FLOW_POINTS,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PRED_FLOW_DIRECTION,
    PRED_FLOW_POINTS,
    PRED_FLOW_SCALE,
    PRED_FLOW_VISIBLE,
)
from flip_rl.errors import InputError
from flip_rl.modules.blocks import (
    PatchEmbed,
    Transformer,
    fourier_point_features,
    patchify,
    resolve_keys,
    sincos_embed_2d,
    with_keys,
)
from flip_rl.modules.checks import check_finite, check_last_dim, check_pixels
from flip_rl.modules.pretrained import Pretrained, network_section

PRED_POINTS = PRED_FLOW_POINTS
PRED_SCALE = PRED_FLOW_SCALE
PRED_DIRECTION = PRED_FLOW_DIRECTION
PRED_VISIBLE = PRED_FLOW_VISIBLE
IN_KEYS = (HISTORY_PIXELS, FLOW_POINTS, LANGUAGE_EMBEDDING)  # history, query / flow points, language
OUT_KEYS = (PRED_FLOW_POINTS, PRED_FLOW_SCALE, PRED_FLOW_DIRECTION, PRED_FLOW_VISIBLE)

VARIANTS = ("cvae", "abs", "noaux", "diffusion")
GeneratorArg = torch.Generator | Sequence[torch.Generator] | None


def visible_in_image(points: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Whether tracks ``...×2`` (u, v pixels) lie inside an H×W image → ``...`` bool."""
    u, v = points[..., 0], points[..., 1]
    return (u >= 0) & (u < width) & (v >= 0) & (v < height)


@dataclass(frozen=True)
class ActionShapes:
    """The data shapes an action module is built for (from the store's meta and the config)."""

    history: int  # h, frames of image history
    horizon: int  # L, points per track (step 0 = the query point)
    views: int  # V
    embedding_dim: int  # E, language embedding width
    # H = W of the image history, pixels (the store's meta image_size); None: not checked (checkpoints
    # written before this field was recorded load with None)
    image_size: int | None = None


@dataclass
class ActionContext:
    """Everything the decoder needs that does not depend on z: embedded once, decoded for many z.

    image: B×(V·N)×D, query: B×(V·K)×D, language: B×T×D tokens; grid: B×V×K×2 query points (pixels);
    patches: B×(V·N)×(p·p·3h) reconstruction targets in [-1, 1]; image_hw: (H, W).
    """

    image: torch.Tensor
    query: torch.Tensor
    language: torch.Tensor
    grid: torch.Tensor
    patches: torch.Tensor
    image_hw: tuple[int, int]

    @property
    def batch_size(self) -> int:
        return self.image.shape[0]

    def repeat(self, n: int) -> ActionContext:
        """Each element repeated n times in a row (B → B·n, element b at rows b·n .. b·n+n-1)."""
        r = lambda x: x.repeat_interleave(n, dim=0)  # noqa: E731
        return ActionContext(
            r(self.image), r(self.query), r(self.language), r(self.grid), r(self.patches), self.image_hw
        )


@dataclass
class FlowPrediction:
    """A decoded flow: points B×V×L×K×2 px, scale B×V×(L-1)×K px, direction B×V×(L-1)×K×2 unit."""

    points: torch.Tensor
    scale: torch.Tensor
    direction: torch.Tensor


def flow_unit_px(image_hw: tuple[int, int], flow_gain: float) -> float:
    """Pixels per flow unit."""
    return min(image_hw) / (2.0 * flow_gain)


def reparameterize(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """z = mu + std · eps with std = exp(logvar / 2) (the official FLIP code squares this once too often)."""
    return mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)


def rebuild_flow(grid: torch.Tensor, scale: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Cumulative flow from the query points: grid B×V×K×2, scale B×V×S×K, direction B×V×S×K×2 → B×V×(S+1)×K×2."""
    deltas = scale.unsqueeze(-1) * direction
    return torch.cat([grid.unsqueeze(2), grid.unsqueeze(2) + deltas.cumsum(dim=2)], dim=2)


def scale_direction_from_points(points: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step scale (>= 0) and unit direction of a flow B×V×L×K×2 (zero steps get direction (1, 0))."""
    delta = points[:, :, 1:] - points[:, :, :-1]
    scale = delta.norm(dim=-1)
    fallback = torch.zeros_like(delta)
    fallback[..., 0] = 1.0
    direction = torch.where((scale > eps).unsqueeze(-1), delta / scale.clamp_min(eps).unsqueeze(-1), fallback)
    return scale, direction


def check_action_inputs(
    td: TensorDictBase,
    shapes: ActionShapes,
    need_target: bool = False,
    keys: Sequence[NestedKey] = IN_KEYS,
) -> None:
    """Raise :class:`InputError` naming the first input of the wrong shape or dtype.

    ``keys``: where the history pixels, the (query or target) flow points and the language embedding are.
    """
    pixels_key, points_key, language_key = keys
    pixels = td.get(pixels_key, None)
    if pixels is None or pixels.dim() != 6 or pixels.dtype != torch.uint8:
        got = None if pixels is None else f"{tuple(pixels.shape)} {pixels.dtype}"
        raise InputError(f"action module: {pixels_key} must be B×h×V×3×H×W uint8, got {got}")
    b, h, v = pixels.shape[:3]
    if h != shapes.history or v != shapes.views or pixels.shape[3] != 3:
        raise InputError(
            f"action module: {pixels_key} is {tuple(pixels.shape)}; the model expects "
            f"h={shapes.history}, V={shapes.views}, 3 channels"
        )
    check_pixels(pixels, f"action module: {pixels_key}", views=shapes.views, size=shapes.image_size)
    points = td.get(points_key, None)
    ndims = (5,) if need_target else (4, 5)  # B×V×K×2 query points are read as L' = 1
    if points is None or points.dim() not in ndims or points.shape[0] != b or points.shape[1] != v:
        got = None if points is None else tuple(points.shape)
        want = "B×V×L×K×2" if need_target else "B×V×L×K×2 (or query points B×V×K×2)"
        raise InputError(f"action module: {points_key} must be {want} with B={b}, V={v}, got {got}")
    check_last_dim(points, points_key, 2)
    if need_target and points.shape[2] != shapes.horizon:
        raise InputError(
            f"action module: training needs {points_key} with L={shapes.horizon} steps, got {points.shape[2]}"
        )
    lang = td.get(language_key, None)
    if lang is None or lang.shape[-1] != shapes.embedding_dim or lang.dim() not in (2, 3):
        got = None if lang is None else tuple(lang.shape)
        raise InputError(
            f"action module: {language_key!r} must be B×E or B×T×E with E={shapes.embedding_dim}, got {got}"
        )
    check_finite(lang, language_key)


class ActionTokenizer(nn.Module):
    """Embeds image history, query points, language (and, for the posterior, true flows) as D-wide tokens."""

    def __init__(self, cfg: ActionConfig, shapes: ActionShapes):
        super().__init__()
        if shapes.views > cfg.max_views:
            raise InputError(f"action module: {shapes.views} views > action.max_views={cfg.max_views}")
        d = cfg.hidden
        self.cfg, self.shapes = cfg, shapes
        self.patch = PatchEmbed(3 * shapes.history, d, cfg.patch_size)
        self.view_embed = nn.Embedding(cfg.max_views, d)
        point_dim = 2 + 4 * cfg.point_freqs + 3 * shapes.history  # Fourier code + the point's pixel colours
        self.local_proj = nn.Linear(d, d)  # the patch feature under each query point
        self.query_proj = nn.Sequential(nn.Linear(point_dim, d), nn.GELU(approximate="tanh"), nn.Linear(d, d))
        self.flow_proj = nn.Sequential(
            nn.Linear(2 * (shapes.horizon - 1), d), nn.GELU(approximate="tanh"), nn.Linear(d, d)
        )
        self.lang_proj = nn.Linear(shapes.embedding_dim, d)
        nn.init.normal_(self.view_embed.weight, std=0.02)

    def context(self, td: TensorDictBase, keys: Sequence[NestedKey] = IN_KEYS) -> ActionContext:
        """Tokens of ``td``'s history, query points (``flow[:, :, 0]``) and language, read at ``keys``."""
        pixels_key, points_key, language_key = keys
        pixels = td.get(pixels_key)
        b, h, v, c, hh, ww = pixels.shape
        x = pixels.float().div(127.5).sub(1.0).permute(0, 2, 1, 3, 4, 5).reshape(b * v, h * c, hh, ww)
        tokens = self.patch(x)  # (B·V)×N×D
        p, d = self.cfg.patch_size, self.cfg.hidden
        gh, gw = hh // p, ww // p
        pos = sincos_embed_2d(gh, gw, d).to(tokens)
        views = self.view_embed.weight[:v]  # V×D
        patches = patchify(x, p).view(b, v * gh * gw, -1)

        points = td.get(points_key)
        grid = (points if points.dim() == 4 else points[:, :, 0]).float()  # B×V×K×2
        k = grid.shape[2]
        # where each query point lies, in grid_sample's [-1, 1] coordinates (u = column + 0.5 convention)
        where = (grid / torch.tensor([ww, hh], dtype=grid.dtype, device=grid.device) * 2 - 1).view(
            b * v, k, 1, 2
        )
        colours = F.grid_sample(x, where, align_corners=False).view(b, v, -1, k).transpose(-1, -2)
        fmap = tokens.transpose(1, 2).reshape(b * v, d, gh, gw)
        local = F.grid_sample(fmap, where, align_corners=False).view(b, v, d, k).transpose(-1, -2)
        feats = torch.cat([fourier_point_features(grid, (hh, ww), self.cfg.point_freqs), colours], dim=-1)
        query = self.query_proj(feats) + self.local_proj(local) + views[None, :, None]  # B×V×K×D
        tokens = tokens.view(b, v, gh * gw, d) + pos + views[None, :, None]

        lang = td.get(language_key).float()
        lang = self.lang_proj(lang if lang.dim() == 3 else lang.unsqueeze(1))
        return ActionContext(
            image=tokens.flatten(1, 2),
            query=query.flatten(1, 2),
            language=lang,
            grid=grid,
            patches=patches,
            image_hw=(hh, ww),
        )

    def flow_tokens(self, ctx: ActionContext, points: torch.Tensor) -> torch.Tensor:
        """True flow B×V×L×K×2 px → one token per track, B×(V·K)×D (the query token + its motion code)."""
        unit = flow_unit_px(ctx.image_hw, self.cfg.flow_gain)
        rel = (points[:, :, 1:] - points[:, :, :1]) / unit  # B×V×(L-1)×K×2
        rel = rel.permute(0, 1, 3, 2, 4).flatten(3)  # B×V×K×(2(L-1))
        return ctx.query + self.flow_proj(rel).flatten(1, 2)


class PretrainedActionModule(Pretrained):
    """``save_pretrained`` / ``from_pretrained`` of the action modules (:class:`FlowCVAE`,
    ``FlowDiffusion``): the config names the variant, so ``PretrainedActionModule.from_pretrained`` rebuilds
    either; ``FlowCVAE.from_pretrained`` refuses a diffusion module's directory."""

    pretrained_kind = "an action-module"
    pretrained_keys = ("action", "shapes")
    cfg: ActionConfig
    shapes: ActionShapes

    def pretrained_config(self) -> dict[str, Any]:
        """The ActionConfig less its training settings and the data shapes, as a checkpoint's record."""
        arch = network_section(self.cfg)
        return {"action": arch, "shapes": dataclasses.asdict(self.shapes)}

    @classmethod
    def build_pretrained(cls, config: dict[str, Any], source: Path) -> TensorDictModuleBase:
        """An untrained module of the saved variant (:func:`make_action_module`)."""
        acfg = config_from_dict(ActionConfig, config["action"])
        try:
            shapes = ActionShapes(**config["shapes"])
        except TypeError:
            fields = [f.name for f in dataclasses.fields(ActionShapes)]
            raise CheckpointError(
                f"{source}: action shapes {config['shapes']} do not fit this flip_rl's ActionShapes ({fields})"
            ) from None
        return make_action_module(acfg, shapes)


class FlowCVAE(PretrainedActionModule, TensorDictModuleBase):
    """Transformer CVAE over flows (variants ``cvae``, ``noaux``, ``abs``); see the module docstring.

    Args:
        cfg: the network settings. shapes: the data shapes it is built for.
        in_keys: history pixels, flow points (``[:, :, 0]`` read: the query points; or B×V×K×2 query points),
            language embedding.
        out_keys: predicted points, scale, direction, visibility (defaults ``("pred_flow", ...)``).
    """

    def __init__(
        self,
        cfg: ActionConfig,
        shapes: ActionShapes,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        super().__init__()
        if cfg.variant not in ("cvae", "abs", "noaux"):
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


def write_prediction(
    td: TensorDictBase, pred: FlowPrediction, out_keys: Sequence[NestedKey], image_hw: tuple[int, int]
) -> TensorDictBase:
    """Write a flow's points, scale, direction and in-image visibility at ``out_keys``; returns ``td``."""
    points_key, scale_key, direction_key, visible_key = out_keys
    td.set(points_key, pred.points)
    td.set(scale_key, pred.scale)
    td.set(direction_key, pred.direction)
    td.set(visible_key, visible_in_image(pred.points, *image_hw))
    return td


def make_action_module(
    cfg: ActionConfig,
    shapes: ActionShapes,
    *,
    in_keys: Sequence[NestedKey] | None = None,
    out_keys: Sequence[NestedKey] | None = None,
) -> TensorDictModuleBase:
    """The action module of ``cfg.variant``: :class:`FlowCVAE` (cvae, abs, noaux) or ``FlowDiffusion``."""
    if cfg.variant not in VARIANTS:
        raise InputError(f"action.variant={cfg.variant!r}; expected one of {VARIANTS}")
    if cfg.variant == "diffusion":
        from flip_rl.modules.action_diffusion import FlowDiffusion  # it subclasses this module's classes

        return FlowDiffusion(cfg, shapes, in_keys=in_keys, out_keys=out_keys)
    return FlowCVAE(cfg, shapes, in_keys=in_keys, out_keys=out_keys)


def load_action_module(ckpt: str | Path, device: str | torch.device = "cpu") -> TensorDictModuleBase:
    """The action module of a checkpoint (a run dir, its ``ckpt/`` or one ``step_*`` dir: its EMA weights) or
    of a pretrained directory, of the saved variant, in eval mode (:meth:`PretrainedActionModule.from_pretrained`)."""
    return PretrainedActionModule.from_pretrained(ckpt, device)
