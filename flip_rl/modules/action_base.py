"""What the action modules share: keys, data shapes, input checks, the tokenizer, the decoded flow and the
``save_pretrained`` / ``from_pretrained`` base class, :class:`PretrainedActionModule`.

The variants subclass :class:`PretrainedActionModule` in their own modules — :class:`~flip_rl.modules.action.FlowCVAE`
(cvae, abs, noaux) in :mod:`flip_rl.modules.action`, :class:`~flip_rl.modules.action_diffusion.FlowDiffusion`
in :mod:`flip_rl.modules.action_diffusion` — and register for the variants they build, so the base class's
loader builds either without importing them. :mod:`flip_rl.modules.action` imports both and re-exports every
name of this module; import from there (shapes and keys: see its docstring).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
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
from flip_rl.modules.blocks import PatchEmbed, fourier_point_features, patchify, sincos_embed_2d
from flip_rl.modules.checks import check_finite, check_last_dim, check_pixels
from flip_rl.modules.pretrained import Pretrained, network_section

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


def rebuild_flow(grid: torch.Tensor, scale: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Cumulative flow from the query points: grid B×V×K×2, scale B×V×S×K, direction B×V×S×K×2 → B×V×(S+1)×K×2."""
    deltas = scale.unsqueeze(-1) * direction
    return torch.cat([grid.unsqueeze(2), grid.unsqueeze(2) + deltas.cumsum(dim=2)], dim=2)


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


_VARIANT_CLASSES: dict[str, type[PretrainedActionModule]] = {}  # variant -> the class that builds it


def _where(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


class PretrainedActionModule(Pretrained):
    """``save_pretrained`` / ``from_pretrained`` of the action modules
    (:class:`~flip_rl.modules.action.FlowCVAE`, :class:`~flip_rl.modules.action_diffusion.FlowDiffusion`):
    the config names the variant, so ``PretrainedActionModule.from_pretrained`` rebuilds either;
    ``FlowCVAE.from_pretrained`` refuses a diffusion module's directory.

    A concrete subclass names the ``ActionConfig.variant`` values it builds in :attr:`variants` and is
    registered for them as its class is created (:func:`action_module_class`); it is built as
    ``cls(cfg, shapes, in_keys=..., out_keys=...)``.
    """

    pretrained_kind = "an action-module"
    pretrained_keys = ("action", "shapes")
    variants: ClassVar[tuple[str, ...]] = ()  # the ActionConfig.variant values this class builds
    cfg: ActionConfig
    shapes: ActionShapes

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for variant in cls.__dict__.get("variants", ()):
            if variant not in VARIANTS:
                raise TypeError(f"{cls.__name__}.variants: {variant!r} is not one of {VARIANTS}")
            other = _VARIANT_CLASSES.get(variant)
            if other is not None and _where(other) != _where(cls):  # the same class again: a module reload
                raise TypeError(f"action variant {variant!r}: built by {_where(other)} and {_where(cls)}")
            _VARIANT_CLASSES[variant] = cls

    def pretrained_config(self) -> dict[str, Any]:
        """The ActionConfig less its training settings and the data shapes, as a checkpoint's record."""
        arch = network_section(self.cfg)
        return {"action": arch, "shapes": dataclasses.asdict(self.shapes)}

    @classmethod
    def build_pretrained(cls, config: dict[str, Any], source: Path) -> TensorDictModuleBase:
        """An untrained module of the saved variant (the class :func:`action_module_class` names)."""
        acfg = config_from_dict(ActionConfig, config["action"])
        try:
            shapes = ActionShapes(**config["shapes"])
        except TypeError:
            fields = [f.name for f in dataclasses.fields(ActionShapes)]
            raise CheckpointError(
                f"{source}: action shapes {config['shapes']} do not fit this flip_rl's ActionShapes ({fields})"
            ) from None
        return action_module_class(acfg.variant)(acfg, shapes)


def action_module_class(variant: str) -> type[PretrainedActionModule]:
    """The class that builds action modules of ``variant`` (an ``ActionConfig.variant``): ``FlowCVAE`` for
    cvae, abs and noaux, ``FlowDiffusion`` for diffusion. Importing :mod:`flip_rl.modules.action` defines
    (and so registers) both; an unknown variant is an :class:`InputError`."""
    if variant not in VARIANTS:
        raise InputError(f"action.variant={variant!r}; expected one of {VARIANTS}")
    if variant not in _VARIANT_CLASSES:
        raise InputError(
            f"action.variant={variant!r}: its module class is not defined yet (import flip_rl.modules.action, "
            "which imports every variant)"
        )
    return _VARIANT_CLASSES[variant]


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
