"""The plan-conditioned diffusion policy: observation history + language + plan → a chunk of robot actions.

Diffusion Policy (Chi et al.) with FLIP's plan as extra condition. A chunk of ``Ta`` actions (B×Ta×7,
normalised to [-1, 1] with min/max statistics of the training data) is denoised by a small network:

    image tokens    = ``image_encoder="keypoints"``: per view, a small GroupNorm CNN with spatial-softmax
                      keypoints → 1 token per image (:mod:`flip_rl.modules.keypoint_encoder`);
                      ``"patch"``: a shared patch stem + two convolutions, pooled to n = tokens² per image
    context tokens  = [language, proprio (h), history images (h·V·n), flow tracks (V·K), video plan (L'·V·n)]
                      each with a type / time / view code, mixed by ``context_depth`` transformer layers
    denoiser        = ``"unet"``: Diffusion Policy's 1-D convolutional U-Net over the chunk
                      (:mod:`flip_rl.modules.unet1d`), FiLM-conditioned on Linear([timestep code, language,
                      the flattened proprio and history-image tokens, the mean context token]);
                      ``"transformer"``: action tokens Linear(noisy action) + position code (B×Ta×D)
                      through ``depth`` AdaLN-Zero blocks: self-attention over the chunk, cross-attention to
                      the context tokens; AdaLN conditioning c = MLP(diffusion timestep) + MLP(language
                      + [``global_condition``] MLP(the flattened proprio and history-image tokens))
    output          = the noise (``prediction_type="epsilon"``), the clean chunk ("sample") or v

Training uses diffusers' ``DDPMScheduler`` (``train_timesteps``, ``squaredcos_cap_v2``); acting uses
``DDIMScheduler`` with ``inference_steps`` steps from the same schedule; the context is encoded once per
call and reused by every denoising step. Variants: ``dp`` reads no plan, ``f`` the flow plan
(B×V×L×K×2 pixel tracks), ``v`` the video plan (B×L×V×3×H×W uint8, first L frames), ``fv`` both.

The plan keys are configurable: training reads the ground-truth annotations (``("flow","points")``,
``("future","pixels")``); :meth:`PlanConditionedDiffusionPolicy.for_planner` returns the same network
reading the planner's ``("plan","flow")`` / ``("plan","video")``.

:meth:`PlanConditionedDiffusionPolicy.save_pretrained` / ``from_pretrained`` (and :func:`load_policy`) save and
rebuild it: the network fields come from the saved config, the runtime fields (:data:`RUNTIME_FIELDS`) from the
caller's config when given.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from flip_rl.checkpoint import CheckpointError
from flip_rl.config import PolicyConfig, config_from_dict, lifetime_fields
from flip_rl.data.schema import (
    ACTION,
    ACTION_DIM,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE_EMBEDDING,
)
from flip_rl.data.schema import PLAN_FLOW as PLANNER_FLOW
from flip_rl.data.schema import PLAN_VIDEO as PLANNER_VIDEO
from flip_rl.data.spec import DataSpec
from flip_rl.errors import InputError
from flip_rl.modules.blocks import (
    AdaLNZeroBlock,
    AdaLNZeroFinalLayer,
    Attention,
    PatchEmbed,
    Transformer,
    fourier_point_features,
    sincos_embed_1d,
    sincos_embed_2d,
)
from flip_rl.modules.checks import check_finite, check_pixels
from flip_rl.modules.keypoint_encoder import ConvKeypointEncoder
from flip_rl.modules.pretrained import Pretrained
from flip_rl.modules.unet1d import ConditionalUnet1D

VARIANTS = ("dp", "f", "v", "fv")
IMAGE_ENCODERS = ("keypoints", "patch")
DENOISERS = ("transformer", "unet")
IMAGE_POOLS = ("avg", "attention")  # how the patch encoder pools its grid into image_tokens² tokens


@dataclass
class PolicyDims:
    """Data shapes the policy is built for (saved with the checkpoint)."""

    history: int  # h, frames of image / proprio history
    views: int  # V
    image_size: int  # H = W, pixels
    proprio_dim: int  # P
    embedding_dim: int  # E, language embedding width
    plan_horizon: int  # L, frames of the flow / video plan
    num_points: int  # K, tracked points per view
    action_horizon: int = 16  # Ta
    action_dim: int = ACTION_DIM

    @classmethod
    def from_spec(cls, spec: DataSpec, action_horizon: int = PolicyConfig.action_horizon) -> PolicyDims:
        """The policy's view of a store's :class:`~flip_rl.data.spec.DataSpec` (what training builds from),
        with the chunk length ``action_horizon`` (the config's ``policy.action_horizon``: a setting, as the
        spec's ``history`` is). The plan is the store's flow tracks (L = ``spec.horizon``, K =
        ``spec.num_points``); a spec without flow tracks or without a proprio width is an InputError."""
        missing = [k for k in ("horizon", "num_points", "proprio_dim") if getattr(spec, k) is None]
        if missing:
            raise InputError(
                f"policy dims: the data spec has no {missing[0]} (a store without "
                f"{'episodes' if missing[0] == 'proprio_dim' else 'flow tracks'}): {spec}"
            )
        if isinstance(action_horizon, bool) or not isinstance(action_horizon, int) or action_horizon < 1:
            raise InputError(f"policy dims: action_horizon={action_horizon!r}; expected an integer >= 1")
        return cls(
            history=spec.history,
            views=spec.views,
            image_size=spec.image_size,
            proprio_dim=spec.proprio_dim,
            embedding_dim=spec.embedding_dim,
            plan_horizon=spec.horizon,
            num_points=spec.num_points,
            action_horizon=action_horizon,
            action_dim=spec.action_dim,
        )

    @classmethod
    def from_sample(cls, td: TensorDictBase, flow_key: Any = ("flow", "points")) -> PolicyDims:
        """The sample-based path: read the dims off a model-sample batch (layout of
        :mod:`flip_rl.data.schema`; the plan under ``flow_key``), for data that comes without a store (tests,
        benchmarks, hand-made batches). On a store's samples it agrees with :meth:`from_spec`, which the
        library's training uses."""
        pix = td.get(HISTORY_PIXELS)
        if pix.dim() != 6:
            raise InputError(f"{HISTORY_PIXELS}: expected B×h×V×3×H×W, got shape {tuple(pix.shape)}")
        flow = td.get(tuple(flow_key) if isinstance(flow_key, list) else flow_key)
        act = td.get(ACTION)
        return cls(
            history=pix.shape[1],
            views=pix.shape[2],
            image_size=pix.shape[-1],
            proprio_dim=td.get(HISTORY_PROPRIO).shape[-1],
            embedding_dim=td.get(LANGUAGE_EMBEDDING).shape[-1],
            plan_horizon=flow.shape[2],
            num_points=flow.shape[3],
            action_horizon=act.shape[1],
            action_dim=act.shape[2],
        )


def _key(k: Any) -> Any:
    """Config keys are lists of strings; tensordict nested keys are tuples."""
    if isinstance(k, (list, tuple)):
        return tuple(k) if len(k) > 1 else k[0]
    return k


class MinMaxNormalizer(nn.Module):
    """Per-dimension min/max → [-1, 1] map of actions or proprio (buffers, so they travel with the checkpoint).

    A dimension whose range is below ``eps`` (e.g. an unused rotation) maps to 0 and back to its minimum.
    """

    def __init__(self, action_dim: int = ACTION_DIM, eps: float = 1e-4):
        super().__init__()
        self.eps = eps
        self.register_buffer("low", -torch.ones(action_dim))
        self.register_buffer("high", torch.ones(action_dim))

    def set_stats(self, low: torch.Tensor, high: torch.Tensor) -> None:
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != self.low.shape or high.shape != self.high.shape:
            raise InputError(f"normaliser stats: expected low/high of shape {tuple(self.low.shape)}")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()) or (high < low).any():
            raise InputError(f"normaliser stats: need finite low <= high, got low={low}, high={high}")
        self.low.copy_(low)
        self.high.copy_(high)

    def _scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        span = self.high - self.low
        valid = span > self.eps
        return torch.where(valid, span, torch.ones_like(span)), valid

    def normalize(self, action: torch.Tensor) -> torch.Tensor:
        """Env units (...×A) → [-1, 1] (values outside the training range map outside it)."""
        span, valid = self._scale()
        x = (action - self.low) / span * 2 - 1
        return torch.where(valid, x, torch.zeros_like(x))

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """[-1, 1] (...×A) → env units."""
        span, valid = self._scale()
        a = (x + 1) / 2 * span + self.low
        return torch.where(valid, a, self.low.expand_as(a))


ActionNormalizer = MinMaxNormalizer  # the name the action normaliser has always had


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Shift each sample's images (B×N×C×H×W, float) by one random integer offset in [-pad, pad] (edge pad)."""
    if pad <= 0:
        return images
    b, n, c, h, w = images.shape
    x = F.pad(images.reshape(b, n * c, h, w), (pad, pad, pad, pad), mode="replicate")
    off = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator).to(images.device)
    rows = (off[:, 0, None] + torch.arange(h, device=images.device))[:, None, :, None]  # B×1×H×1
    cols = (off[:, 1, None] + torch.arange(w, device=images.device))[:, None, None, :]  # B×1×1×W
    x = torch.gather(x, 2, rows.expand(b, n * c, h, x.shape[-1]))
    x = torch.gather(x, 3, cols.expand(b, n * c, h, w))
    return x.reshape(b, n, c, h, w)


class ImageEncoder(nn.Module):
    """Images (N×3×H×W in [-1, 1]) → N×(t·t)×D tokens: patch stem, two GroupNorm conv layers, then a pool.

    ``pool="avg"`` averages each cell of a t×t partition of the patch grid: what a cell holds survives, where
    in the cell it is does not. ``pool="attention"`` gives each of the t·t output tokens a learned query that
    attends over all patches with their 2-D position codes, so an object's position within the image (the
    book relative to the fingers in the eye-in-hand view) reaches the token, as a spatial softmax would.
    """

    def __init__(self, dim: int, patch: int, tokens: int, image_size: int, pool: str = "avg", heads: int = 4):
        super().__init__()
        if image_size % patch:
            raise InputError(f"policy.image_patch={patch} must divide the image size {image_size}")
        grid = image_size // patch
        if tokens > grid:
            raise InputError(f"policy.image_tokens={tokens} exceeds the patch grid {grid}×{grid}")
        if pool not in IMAGE_POOLS:
            raise InputError(f"policy.image_pool={pool!r}; expected one of {IMAGE_POOLS}")
        groups = math.gcd(8, dim)
        self.stem = PatchEmbed(3, dim, patch)
        self.grid = grid
        self.tokens = tokens
        self.pool = pool
        self.convs = nn.Sequential(
            nn.GroupNorm(groups, dim),
            nn.SiLU(),
            nn.Conv2d(dim, dim, 3, padding=1),
            nn.GroupNorm(groups, dim),
            nn.SiLU(),
            nn.Conv2d(dim, dim, 3, padding=1),
        )
        self.register_buffer("pos", sincos_embed_2d(tokens, tokens, dim), persistent=False)
        if pool == "attention":
            self.register_buffer("grid_pos", sincos_embed_2d(grid, grid, dim), persistent=False)
            self.queries = nn.Parameter(torch.randn(tokens * tokens, dim) * 0.02)
            self.pool_norm = nn.LayerNorm(dim)
            self.pool_attn = Attention(dim, heads)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        n = images.shape[0]
        x = self.stem(images).transpose(1, 2).reshape(n, -1, self.grid, self.grid)
        x = x + self.convs(x)
        if self.pool == "attention":
            patches = self.pool_norm(x.flatten(2).transpose(1, 2) + self.grid_pos)  # N×(g·g)×D
            x = self.pool_attn(self.queries.expand(n, -1, -1), patches)
        else:
            x = F.adaptive_avg_pool2d(x, self.tokens).flatten(2).transpose(1, 2)
        return x + self.pos


class PolicyNetwork(nn.Module):
    """The learned parts: condition encoder (images, proprio, language, plan) and the action denoiser.

    ``encode(...)`` → (context B×M×D, global condition: B×D for the transformer, B×(2 + n_obs)·D for the
    U-Net, the language, observation and mean context tokens side by side); ``denoise(x, t, context, cond)``
    → B×Ta×A.
    """

    def __init__(self, cfg: PolicyConfig, dims: PolicyDims):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise InputError(f"policy.variant={cfg.variant!r}; expected one of {VARIANTS}")
        d = cfg.hidden
        self.cfg, self.dims = cfg, dims
        self.use_flow = "f" in cfg.variant
        self.use_video = "v" in cfg.variant
        if cfg.image_encoder not in IMAGE_ENCODERS:
            raise InputError(f"policy.image_encoder={cfg.image_encoder!r}; expected one of {IMAGE_ENCODERS}")
        if cfg.denoiser not in DENOISERS:
            raise InputError(f"policy.denoiser={cfg.denoiser!r}; expected one of {DENOISERS}")
        if cfg.image_encoder == "keypoints":
            # one encoder per camera view (the eye-in-hand and the scene camera see different worlds)
            self.image = nn.ModuleList(
                [
                    ConvKeypointEncoder(d, dims.image_size, cfg.encoder_channels, cfg.keypoints)
                    for _ in range(dims.views)
                ]
            )
            self.image_tokens = 1
        else:
            self.image = ImageEncoder(
                d, cfg.image_patch, cfg.image_tokens, dims.image_size, pool=cfg.image_pool, heads=cfg.heads
            )
            self.image_tokens = cfg.image_tokens**2
        self.view_embed = nn.Parameter(torch.zeros(dims.views, d))
        # token-type codes: 0 language, 1 proprio, 2 history image, 3 flow, 4 video
        self.type_embed = nn.Parameter(torch.zeros(5, d))
        nn.init.normal_(self.view_embed, std=0.02)
        nn.init.normal_(self.type_embed, std=0.02)
        self.language = nn.Linear(dims.embedding_dim, d)
        self.proprio_indices = [int(i) for i in cfg.proprio_indices]
        bad = [i for i in self.proprio_indices if not 0 <= i < dims.proprio_dim]
        if bad or len(set(self.proprio_indices)) != len(self.proprio_indices):
            raise InputError(
                f"policy.proprio_indices={cfg.proprio_indices}: expected distinct indices in "
                f"0..{dims.proprio_dim - 1} (the data's proprio has {dims.proprio_dim} values)"
            )
        proprio_in = len(self.proprio_indices) or dims.proprio_dim
        self.proprio = nn.Linear(proprio_in, d) if cfg.use_proprio else None
        # proprio in [-1, 1] by the training data's min/max (joint angles in rad and finger positions in m
        # differ in range by ~50×); identity until the trainer sets the statistics
        self.proprio_normalizer = MinMaxNormalizer(dims.proprio_dim) if cfg.normalize_proprio else None
        if self.use_flow:
            l_ = dims.plan_horizon
            flow_in = (2 + 4 * cfg.point_freqs) + 2 * (l_ - 1) + (l_ if cfg.use_flow_visibility else 0)
            self.flow = nn.Sequential(nn.Linear(flow_in, d), nn.GELU(approximate="tanh"), nn.Linear(d, d))
        self.context = Transformer(d, cfg.context_depth, cfg.heads, cfg.mlp_ratio)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        n_obs = dims.history * (dims.views * self.image_tokens + (1 if cfg.use_proprio else 0))
        self.obs_mlp = None
        self.unet = None
        if cfg.denoiser == "unet":
            # Diffusion Policy's global condition: timestep, language, every observation token of the
            # history flattened, and the mean of the mixed context (which carries the plan)
            self.cond_proj = nn.Linear((3 + n_obs) * d, cfg.unet_cond)
            self.unet = ConditionalUnet1D(
                dims.action_dim, dims.action_horizon, cfg.unet_cond, list(cfg.unet_channels)
            )
        else:
            self._build_transformer_denoiser(n_obs)

    def _build_transformer_denoiser(self, n_obs: int) -> None:
        """AdaLN-Zero blocks over the action tokens, cross-attending to the context."""
        cfg, dims, d = self.cfg, self.dims, self.cfg.hidden
        self.lang_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        if cfg.global_condition:
            # Diffusion Policy's global FiLM condition: every observation token of the history, flattened
            self.obs_mlp = nn.Sequential(nn.Linear(n_obs * d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_in = nn.Linear(dims.action_dim, d)
        self.register_buffer(
            "action_pos", sincos_embed_1d(torch.arange(dims.action_horizon), d), persistent=False
        )
        self.blocks = nn.ModuleList(
            [
                AdaLNZeroBlock(d, cfg.heads, d, cfg.mlp_ratio, cross_attention=True, context_dim=d)
                for _ in range(cfg.depth)
            ]
        )
        self.final = AdaLNZeroFinalLayer(d, d, dims.action_dim)

    # -- condition -------------------------------------------------------------------------------
    def video_frames(self, num_frames: int) -> list[int]:
        """Indices of the video-plan frames used: every ``video_stride``-th of the first L, the last kept."""
        idx = list(range(self.cfg.video_stride - 1, num_frames, self.cfg.video_stride))
        if not idx or idx[-1] != num_frames - 1:
            idx.append(num_frames - 1)
        return idx

    def _images(self, pix: torch.Tensor, times: torch.Tensor, kind: int) -> torch.Tensor:
        """B×T×V×3×H×W float in [-1, 1] → B×(T·V·n)×D with time, view and type codes."""
        b, t, v = pix.shape[:3]
        if isinstance(self.image, nn.ModuleList):
            tok = torch.stack([enc(pix[:, :, i].flatten(0, 1)) for i, enc in enumerate(self.image)], 1)
            tok = tok.view(b, v, t, -1, tok.shape[-1]).transpose(1, 2)  # B×T×V×n×D
        else:
            tok = self.image(pix.flatten(0, 2))  # (B·T·V)×n×D
            tok = tok.view(b, t, v, -1, tok.shape[-1])
        tcode = sincos_embed_1d(times.to(pix.device), tok.shape[-1])  # T×D
        tok = tok + tcode[None, :, None, None] + self.view_embed[None, None, :, None] + self.type_embed[kind]
        return tok.flatten(1, 3)

    def _flow_tokens(self, points: torch.Tensor, visible: torch.Tensor | None) -> torch.Tensor:
        """B×V×L×K×2 pixel tracks → B×(V·K)×D: Fourier code of the start point + scaled displacements."""
        b, v, l_, k, _ = points.shape
        size = float(self.dims.image_size)
        start = fourier_point_features(points[:, :, 0], (self.dims.image_size,) * 2, self.cfg.point_freqs)
        disp = (points[:, :, 1:] - points[:, :, :1]) / size * 4  # B×V×(L-1)×K×2, ~unit scale
        feats = [start, disp.permute(0, 1, 3, 2, 4).reshape(b, v, k, 2 * (l_ - 1))]
        if self.cfg.use_flow_visibility:
            vis = torch.ones(b, v, l_, k, device=points.device) if visible is None else visible.float()
            feats.append(vis.permute(0, 1, 3, 2))
        tok = self.flow(torch.cat(feats, -1))
        tok = tok + self.view_embed[None, :, None] + self.type_embed[3]
        return tok.flatten(1, 2)

    def encode(
        self,
        history_pixels: torch.Tensor,
        history_proprio: torch.Tensor,
        language: torch.Tensor,
        flow: torch.Tensor | None = None,
        flow_visible: torch.Tensor | None = None,
        video: torch.Tensor | None = None,
        augment: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Condition tokens B×M×D and the global condition B×D (language, plus the flattened observation
        tokens with ``global_condition``). Pixels are uint8 (or float in [0, 255]).

        ``augment``: randomly shift the history images by up to ``random_shift`` pixels (training only).
        """
        d = self.dims
        b = history_pixels.shape[0]
        _check_shape(HISTORY_PIXELS, history_pixels, (b, d.history, d.views, 3, d.image_size, d.image_size))
        check_pixels(history_pixels, HISTORY_PIXELS, views=d.views, size=d.image_size, allow_float=True)
        _check_shape(LANGUAGE_EMBEDDING, language, (b, d.embedding_dim))
        check_finite(language, LANGUAGE_EMBEDDING)
        lang = self.language(language.float())
        tokens = [lang[:, None] + self.type_embed[0]]
        if self.proprio is not None:
            _check_shape(HISTORY_PROPRIO, history_proprio, (b, d.history, d.proprio_dim))
            times = sincos_embed_1d(
                torch.arange(d.history, device=lang.device) - (d.history - 1), lang.shape[-1]
            )
            prop = history_proprio.float()
            if self.proprio_normalizer is not None:
                prop = self.proprio_normalizer.normalize(prop)
            if self.proprio_indices:
                prop = prop[..., self.proprio_indices]
            tokens.append(self.proprio(prop) + times + self.type_embed[1])
        hist = history_pixels.float() / 127.5 - 1
        if augment and self.cfg.random_shift > 0:
            hist = random_shift(hist.flatten(1, 2), self.cfg.random_shift, generator).view_as(hist)
        tokens.append(self._images(hist, torch.arange(d.history) - (d.history - 1), kind=2))
        cond = lang
        obs = torch.cat(tokens[1:], dim=1).flatten(1)  # B×(n_obs·D): proprio and history-image tokens
        if self.obs_mlp is not None:
            cond = cond + self.obs_mlp(obs)
        if self.use_flow:
            if flow is None:
                raise InputError(f"policy variant {self.cfg.variant!r} needs a flow plan")
            _check_shape("flow plan", flow, (b, d.views, d.plan_horizon, d.num_points, 2))
            check_finite(flow, "flow plan")
            tokens.append(self._flow_tokens(flow.float(), flow_visible))
        if self.use_video:
            if video is None:
                raise InputError(f"policy variant {self.cfg.variant!r} needs a video plan")
            if video.dim() != 6 or video.shape[0] != b or video.shape[1] < d.plan_horizon:
                raise InputError(
                    f"video plan: expected B×F×V×3×H×W with F >= {d.plan_horizon}, got {tuple(video.shape)}"
                )
            _check_shape("video plan", video[:, :1], (b, 1, d.views, 3, d.image_size, d.image_size))
            check_pixels(video, "video plan", views=d.views, size=d.image_size, allow_float=True)
            idx = self.video_frames(d.plan_horizon)
            frames = video[:, idx].float() / 127.5 - 1
            tokens.append(self._images(frames, torch.tensor(idx) + 1, kind=4))
        context = self.context(torch.cat(tokens, dim=1))
        if self.unet is not None:
            cond = torch.cat([lang, obs, context.mean(1)], dim=-1)
        return context, cond

    # -- denoiser --------------------------------------------------------------------------------
    def denoise(
        self, noisy: torch.Tensor, timestep: torch.Tensor, context: torch.Tensor, lang: torch.Tensor
    ) -> torch.Tensor:
        """Noisy normalised chunk B×Ta×A, timestep B (int) → model output B×Ta×A."""
        b = noisy.shape[0]
        timestep = (
            torch.as_tensor(timestep, device=noisy.device).expand(b) if timestep.dim() == 0 else timestep
        )
        if self.unet is not None:
            t_code = self.time_mlp(sincos_embed_1d(timestep, context.shape[-1]))
            return self.unet(noisy, self.cond_proj(torch.cat([t_code, lang], dim=-1)))
        c = self.time_mlp(sincos_embed_1d(timestep, context.shape[-1])) + self.lang_mlp(lang)
        x = self.action_in(noisy) + self.action_pos
        for block in self.blocks:
            x = block(x, c, context)
        return self.final(x, c)


def snap_last_dim(actions: torch.Tensor, levels: Sequence[float]) -> torch.Tensor:
    """``actions`` (…×A) with the last dimension moved to the nearest of ``levels`` (none: unchanged)."""
    if not levels:
        return actions
    grid = torch.as_tensor(list(levels), dtype=actions.dtype, device=actions.device)
    nearest = grid[(actions[..., -1:] - grid).abs().argmin(-1, keepdim=True)]
    return torch.cat([actions[..., :-1], nearest], dim=-1)


def _get(td: TensorDictBase, key: Any, what: str = "input") -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise InputError(
            f"policy {what} {key!r} is missing from the tensordict (keys: {list(td.keys(True, True))})"
        )
    return value


def _check_shape(name: Any, x: torch.Tensor, expected: tuple[int, ...]) -> None:
    if tuple(x.shape) != tuple(expected):
        raise InputError(f"{name}: expected shape {tuple(expected)}, got {tuple(x.shape)}")


def make_schedulers(cfg: PolicyConfig) -> tuple[DDPMScheduler, DDIMScheduler]:
    """The training DDPM scheduler and the inference DDIM scheduler over the same noise schedule."""
    common = dict(
        num_train_timesteps=cfg.train_timesteps,
        beta_schedule=cfg.beta_schedule,
        clip_sample=True,
        prediction_type=cfg.prediction_type,
    )
    ddpm = DDPMScheduler(**common)
    ddim = DDIMScheduler(
        **common, set_alpha_to_one=True, steps_offset=0, timestep_spacing=cfg.timestep_spacing
    )
    return ddpm, ddim


# PolicyConfig fields that do not change the network: free to differ between training and use. Every
# field whose lifetime (flip_rl.config) is not "net": train (train, labelled_episodes_per_task), loss
# (random_shift) and eval (inference_steps, gripper_levels, timestep_spacing, ...).
RUNTIME_FIELDS = tuple(
    name for which in ("train", "loss", "eval") for name in lifetime_fields(PolicyConfig, which)
)

# network fields added after checkpoints were first written, with the value those checkpoints were built
# with: an older checkpoint rebuilds the network it holds, whatever today's defaults are
LEGACY_NETWORK_FIELDS = {
    "image_encoder": "patch",
    "global_condition": False,
    "normalize_proprio": False,
    "image_pool": "avg",
    "proprio_indices": [],
    "denoiser": "transformer",
}


def policy_config_from_record(
    record: dict[str, Any],
    source: str | Path,
    cfg: PolicyConfig | None = None,
    runtime: tuple[str, ...] = RUNTIME_FIELDS,
) -> PolicyConfig:
    """The :class:`PolicyConfig` of a saved ``record["policy"]`` (read from ``source``): the saved network
    fields (:data:`LEGACY_NETWORK_FIELDS` where the record predates them), the ``runtime`` fields from ``cfg``
    when given (else the saved ones, else the defaults)."""
    fields = {**LEGACY_NETWORK_FIELDS, **record["policy"]}
    if cfg is not None:
        fields.update({k: getattr(cfg, k) for k in runtime})
    try:
        return config_from_dict(PolicyConfig, fields)
    except (TypeError, InputError) as e:
        raise CheckpointError(f"{source}: policy config does not fit this version of flip_rl ({e})") from e


class PlanConditionedDiffusionPolicy(Pretrained, TensorDictModuleBase):
    """TensorDict policy: reads history pixels / proprio, language and the plan, writes an action chunk.

    in_keys: ``("history","pixels")`` B×h×V×3×H×W uint8, ``("history","proprio")`` B×h×P,
    ``"language_embedding"`` B×E, and per variant the flow plan B×V×L×K×2 (``flow_key``, pixel units)
    and/or the video plan B×F×V×3×H×W uint8 (``video_key``, first L frames used).
    out_keys: ``"action"`` B×Ta×7 in env units (DDIM with ``inference_steps`` steps; the gripper
    dimension snapped to ``cfg.gripper_levels``).

    Args:
        cfg: :class:`PolicyConfig`.
        dims: :class:`PolicyDims` of the data.
        network: share an existing :class:`PolicyNetwork` (and normaliser) instead of building one.
        normalizer: the :class:`ActionNormalizer` to share with ``network``.
        flow_key / video_key: override the config's plan keys (nested keys).
    """

    def __init__(
        self,
        cfg: PolicyConfig,
        dims: PolicyDims,
        network: PolicyNetwork | None = None,
        normalizer: ActionNormalizer | None = None,
        flow_key: Any = None,
        video_key: Any = None,
        action_key: Any = ACTION,
    ):
        super().__init__()
        if dims.action_horizon != cfg.action_horizon:
            raise InputError(
                f"policy.action_horizon={cfg.action_horizon} but the data has chunks of {dims.action_horizon}"
            )
        self.cfg, self.dims = cfg, dims
        self.network = network if network is not None else PolicyNetwork(cfg, dims)
        self.normalizer = normalizer if normalizer is not None else ActionNormalizer(dims.action_dim)
        self.train_scheduler, self.inference_scheduler = make_schedulers(cfg)
        self.flow_key = _key(flow_key if flow_key is not None else cfg.flow_key)
        self.flow_visible_key = _key(cfg.flow_visible_key) if cfg.use_flow_visibility else None
        self.video_key = _key(video_key if video_key is not None else cfg.video_key)
        self.action_key = action_key
        keys: list[Any] = [HISTORY_PIXELS, LANGUAGE_EMBEDDING]
        if cfg.use_proprio:
            keys.append(HISTORY_PROPRIO)
        if self.network.use_flow:
            keys.append(self.flow_key)
            if self.flow_visible_key is not None:
                keys.append(self.flow_visible_key)
        if self.network.use_video:
            keys.append(self.video_key)
        self.in_keys = keys
        self.out_keys = [action_key]

    def with_keys(self, flow_key: Any = None, video_key: Any = None) -> PlanConditionedDiffusionPolicy:
        """The same network and normaliser (shared parameters) reading the plan from other keys."""
        return PlanConditionedDiffusionPolicy(
            self.cfg,
            self.dims,
            network=self.network,
            normalizer=self.normalizer,
            flow_key=flow_key if flow_key is not None else self.flow_key,
            video_key=video_key if video_key is not None else self.video_key,
            action_key=self.action_key,
        )

    def for_planner(self) -> PlanConditionedDiffusionPolicy:
        """Shared-weight view reading the planner's ``("plan","flow")`` and ``("plan","video")``."""
        return self.with_keys(flow_key=PLANNER_FLOW, video_key=PLANNER_VIDEO)

    def encode(self, td: TensorDictBase, augment: bool = False, generator: torch.Generator | None = None):
        """Context tokens and language code of a batch (see :meth:`PolicyNetwork.encode`)."""
        net = self.network
        return net.encode(
            _get(td, HISTORY_PIXELS),
            _get(td, HISTORY_PROPRIO) if self.cfg.use_proprio else None,
            _get(td, LANGUAGE_EMBEDDING),
            flow=_get(td, self.flow_key, "flow plan") if net.use_flow else None,
            flow_visible=_get(td, self.flow_visible_key) if self.flow_visible_key is not None else None,
            video=_get(td, self.video_key, "video plan") if net.use_video else None,
            augment=augment,
            generator=generator,
        )

    def predict(
        self,
        td: TensorDictBase,
        noisy: torch.Tensor,
        timestep: torch.Tensor,
        augment: bool = False,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Model output (noise / sample / v) for a noisy normalised chunk B×Ta×A at timesteps B."""
        context, lang = self.encode(td, augment=augment, generator=generator)
        return self.network.denoise(noisy, timestep, context, lang)

    @torch.no_grad()
    def sample(
        self, td: TensorDictBase, steps: int | None = None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """DDIM sampling: an action chunk B×Ta×A in env units."""
        steps = self.cfg.inference_steps if steps is None else int(steps)
        if not 1 <= steps <= self.cfg.train_timesteps:
            raise InputError(f"DDIM steps={steps}; expected 1..{self.cfg.train_timesteps}")
        context, lang = self.encode(td)
        b = context.shape[0]
        x = torch.randn(
            b, self.dims.action_horizon, self.dims.action_dim, generator=generator, device="cpu"
        ).to(context.device)
        sched = self.inference_scheduler
        sched.set_timesteps(steps)
        for t in sched.timesteps:
            out = self.network.denoise(x, t.to(context.device).expand(b), context, lang)
            x = sched.step(out, int(t), x).prev_sample
        return snap_last_dim(self.normalizer.unnormalize(x.clamp(-1, 1)), self.cfg.gripper_levels)

    def forward(self, tensordict: TensorDictBase, generator: torch.Generator | None = None, **kwargs):
        chunk = self.sample(tensordict, generator=generator)
        tensordict.set(self.action_key, chunk)
        return tensordict

    def describe(self) -> dict[str, Any]:
        """JSON-able description (config + dims) from which :func:`build_policy` rebuilds it."""
        return {"policy": dataclasses.asdict(self.cfg), "dims": dataclasses.asdict(self.dims)}

    # -- save_pretrained / from_pretrained (flip_rl.modules.pretrained) ------------------------------
    pretrained_kind = "a policy"
    pretrained_keys = ("policy", "dims")

    def pretrained_config(self) -> dict[str, Any]:
        """The config (less its ``train`` section), dims and language encoder name, as a checkpoint's record."""
        desc = self.describe()
        desc["policy"].pop("train")
        desc["language_encoder"] = getattr(self, "language_encoder_name", None)
        return desc

    @classmethod
    def build_pretrained(
        cls, config: dict[str, Any], source: Path, cfg: PolicyConfig | None = None
    ) -> PlanConditionedDiffusionPolicy:
        """An untrained policy of the saved network; ``cfg`` supplies the runtime fields but ``train``."""
        pcfg = policy_config_from_record(
            config, source, cfg, tuple(f for f in RUNTIME_FIELDS if f != "train")
        )
        try:
            dims = PolicyDims(**config["dims"])
        except TypeError as e:
            raise CheckpointError(f"{source}: policy dims do not fit this version of flip_rl ({e})") from e
        policy = cls(pcfg, dims)
        policy.language_encoder_name = config.get("language_encoder")  # None: not recorded (use the config's)
        return policy


def policy_config_from_checkpoint(
    ckpt_dir: str | Path, cfg: PolicyConfig | None = None, runtime: tuple[str, ...] = RUNTIME_FIELDS
) -> PolicyConfig:
    """The saved network settings (variant, widths, ...) of a policy checkpoint or pretrained directory, with
    the ``runtime`` fields taken from ``cfg``.

    Continuing training (fine-tuning) or acting with a checkpoint must rebuild the network it was trained
    with, whatever ``policy.*`` network fields the current config holds.
    """
    source = PlanConditionedDiffusionPolicy.pretrained_source(ckpt_dir)
    return policy_config_from_record(source.config, source.path, cfg, runtime)


def load_policy(
    ckpt_dir: str | Path, device: str | torch.device = "cpu", cfg: PolicyConfig | None = None
) -> PlanConditionedDiffusionPolicy:
    """The policy of a checkpoint (a run dir, its ``ckpt/`` or one ``step_*`` dir: its EMA weights) or of a
    pretrained directory, in eval mode (:meth:`PlanConditionedDiffusionPolicy.from_pretrained`).

    ``cfg`` supplies the runtime fields (DDIM ``inference_steps``, ...); the network fields always come
    from the saved config. The action normaliser statistics are restored from the weights.
    """
    return PlanConditionedDiffusionPolicy.from_pretrained(ckpt_dir, device, cfg=cfg)


def build_policy(description: dict[str, Any]) -> PlanConditionedDiffusionPolicy:
    """Rebuild an (untrained) policy from :meth:`PlanConditionedDiffusionPolicy.describe`'s output."""
    try:
        cfg = config_from_dict(PolicyConfig, description["policy"])
        dims = PolicyDims(**description["dims"])
    except (KeyError, TypeError) as e:
        raise InputError(f"policy description: expected keys 'policy' and 'dims' ({e})") from e
    return PlanConditionedDiffusionPolicy(cfg, dims)
