"""FLIP's dynamics module: a flow-conditioned latent video DiT that generates the next L frames.

Network (:class:`VideoDiT`, latent space):
    tokens   history latents (clean) ++ noisy future latents, h + L frames, each patchified into P tokens;
             2-D sin-cos position within the frame + 1-D sin-cos position in time.
    blocks   AdaLN-Zero blocks alternating SPATIAL attention (the P tokens of one frame) and TEMPORAL
             attention (one location across the h + L frames).
    c        diffusion timestep + language (+ view) embedding → AdaLN-Zero modulation of every block.
    flow     one token per query point: an MLP over its L×2 track (Fourier features, displacement) and
             its L visibilities; attended by CROSS-attention from every frame's tokens in the spatial
             blocks (variant ``flip``; the temporal blocks have none: it would repeat the K flow tokens
             for each of the P locations, the most expensive place to put it). The context is one per
             clip: its keys / values are computed once and all T·P queries of the clip read them.
    output   AdaLN-Zero final layer on the future tokens only: the history is never noised, never
             denoised and never in the loss.

Flow warp (``DynamicsConfig.flow_warp``, :mod:`flip_rl.modules.flow_warp`): the last history latent,
warped by the conditioning flow to each of the L future frames, is ``condition``: C extra input channels
of the future frames' patch embedding (zeros on the history frames), or ``residual``: that too, and the
base of the diffused variable (future latents minus the warped latents; :meth:`VideoGenerator.finish_sample`
adds it back). Future frame t+j reads flow step j; the last one (t+L, past the flow) extrapolates the last
step's motion. Without flow (classifier-free guidance's unconditional branch, dropped training rows) the
warp is the unwarped last latent.

Variants (``DynamicsConfig.variant``): ``flip`` (ours); ``sc`` (the flow tokens mean-pooled and added to
the AdaLN conditioning vector, no cross-attention: FLIP's Ours-SC); ``noflow`` (history + language only).

Multi-view: views are folded into the batch (N = B·V). Each view is generated from its own history, its
own view's flow tokens and a learned view embedding; the module generates ALL views of the sample.

Sampling (:meth:`VideoGenerator.sample_latents`): diffusers' DDIM (eta = 0), DPM-Solver++ or ancestral
DDPM at a configurable number of steps, batch-first, with optional classifier-free guidance on flow +
language (the model is trained with them dropped together at ``cond_drop_prob``). DDIM and DPM-Solver
read only the mean half of the output; DDPM draws fresh noise every step with the learned variance
(``learn_sigma``: diffusers' ``learned_range``) or else the fixed posterior variance (``fixed_small``).
``encode_history`` computes the history latents once so a planner can reuse them across its candidates.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler
from diffusers.utils.torch_utils import randn_tensor
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from flip_rl.config import AutoencoderConfig, DynamicsConfig, config_from_dict
from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    HISTORY_LATENTS,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PRED_FUTURE_LATENTS,
    PRED_FUTURE_PIXELS,
)
from flip_rl.data.schema import FUTURE_LATENTS as FUTURE_LATENTS
from flip_rl.errors import InputError
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.modules.blocks import (
    AdaLNZeroBlock,
    AdaLNZeroFinalLayer,
    Mlp,
    PatchEmbed,
    fourier_point_features,
    resolve_keys,
    sincos_embed_1d,
    sincos_embed_2d,
    unpatchify,
    with_keys,
)
from flip_rl.modules.checks import check_finite, check_pixels
from flip_rl.modules.flow_warp import warp_by_tracks
from flip_rl.modules.pretrained import Pretrained, network_section

IN_KEYS = (HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING)
OUT_KEYS = (PRED_FUTURE_PIXELS, PRED_FUTURE_LATENTS)
VARIANTS = ("flip", "sc", "noflow")
SAMPLERS = ("ddim", "dpmsolver", "ddpm")  # ddpm: ancestral (the official FLIP planner's, 500 steps)
FLOW_WARPS = ("none", "condition", "residual")
# network fields added after checkpoints were first written, with the value those checkpoints were built
# with: an older checkpoint rebuilds the network it holds, whatever today's defaults are
LEGACY_NETWORK_FIELDS = {"flow_warp": "none"}
Scheduler = DDIMScheduler | DPMSolverMultistepScheduler | DDPMScheduler


def make_sampling_scheduler(cfg: DynamicsConfig, sampler: str | None = None) -> Scheduler:
    """A fresh diffusers sampling scheduler matching the training noise: DDIM (eta = 0), DPM-Solver++, or
    ancestral DDPM (variance ``learned_range`` with ``cfg.learn_sigma``, else ``fixed_small``)."""
    sampler = cfg.sampler if sampler is None else sampler
    common = dict(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        prediction_type=cfg.prediction_type,
        timestep_spacing=cfg.timestep_spacing,
    )
    if sampler == "ddim":
        return DDIMScheduler(clip_sample=False, set_alpha_to_one=True, **common)
    if sampler == "dpmsolver":
        return DPMSolverMultistepScheduler(algorithm_type="dpmsolver++", **common)
    if sampler == "ddpm":
        variance = "learned_range" if cfg.learn_sigma else "fixed_small"
        return DDPMScheduler(clip_sample=False, variance_type=variance, **common)
    raise InputError(f"dynamics.sampler={sampler!r}; expected one of {SAMPLERS}")


def fold_views(x: torch.Tensor, time_dim: bool = True) -> torch.Tensor:
    """B×T×V×... → (B·V)×T×... (``time_dim``), or B×V×... → (B·V)×... ; row b·V + v is view v of sample b."""
    if time_dim:
        x = x.transpose(1, 2)
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def unfold_views(x: torch.Tensor, views: int) -> torch.Tensor:
    """(B·V)×T×... → B×T×V×... (inverse of :func:`fold_views` with a time dim)."""
    x = x.reshape(x.shape[0] // views, views, *x.shape[1:])
    return x.transpose(1, 2)


def _scheduler_step(
    scheduler: Scheduler,
    out: torch.Tensor,
    t: torch.Tensor,
    x: torch.Tensor,
    generator: torch.Generator | list[torch.Generator] | None,
) -> torch.Tensor:
    """One sampler step on N×L×C×h×w ``x``; ``out`` N×L×C×h×w, or N×L×2C×h×w (mean ++ learned variance,
    which diffusers splits off along dim 1: the step runs channel-first)."""
    if out.shape[2] == x.shape[2]:
        return scheduler.step(out, t, x, generator=generator).prev_sample
    prev = scheduler.step(out.transpose(1, 2), t, x.transpose(1, 2), generator=generator).prev_sample
    return prev.transpose(1, 2)


def future_frame_tracks(points: torch.Tensor, visible: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tracks of frames t .. t+L-1 (N×L×K×2, N×L×K) → tracks of frames t .. t+L (N×(L+1)×K×2, N×(L+1)×K):
    step L extrapolates the last step's motion (visible where both of its steps are); with L = 1, no motion."""
    prev = points[:, -2] if points.shape[1] > 1 else points[:, -1]
    seen = visible[:, -2] if points.shape[1] > 1 else visible[:, -1]
    last = 2 * points[:, -1] - prev
    return torch.cat([points, last[:, None]], 1), torch.cat([visible, (visible[:, -1] & seen)[:, None]], 1)


class FlowTokenizer(nn.Module):
    """One token per query point: tracks N×L×K×2 (pixels) + visibility N×L×K → tokens N×K×D.

    Per point the features are, for each of the L steps, Fourier features of its [-1, 1] position, its
    displacement from the start (× ``displacement_gain``, in [-1, 1] units) and its visibility.
    """

    def __init__(
        self, horizon: int, image_size: int, n_freqs: int, dim: int, displacement_gain: float = 10.0
    ):
        super().__init__()
        self.horizon = horizon
        self.image_size = image_size
        self.n_freqs = n_freqs
        self.displacement_gain = displacement_gain
        in_dim = horizon * (2 + 4 * n_freqs + 2 + 1)
        self.mlp = Mlp(in_dim, mlp_ratio=dim / in_dim, out_dim=dim)

    def forward(self, points: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
        n, length, k, _ = points.shape
        size = (self.image_size, self.image_size)
        pos = fourier_point_features(points, size, self.n_freqs)  # N×L×K×F
        disp = (points - points[:, :1]) * (2.0 / self.image_size) * self.displacement_gain
        feats = torch.cat([pos, disp, visible.float()[..., None]], dim=-1)  # N×L×K×(F+3)
        feats = feats.permute(0, 2, 1, 3).reshape(n, k, -1)
        return self.mlp(feats)


class VideoDiT(nn.Module):
    """The denoiser: noisy future latents N×L×C×h×w + clean history N×h'×C×h×w → N×L×C_out×h×w.

    ``C_out`` is C, or 2C with ``learn_sigma`` (the second half parameterises the variance as in DiT).
    ``drop_cond`` (N bool) replaces flow and language by learned null conditions (classifier-free guidance).
    With ``flow_warp`` the future frames also read ``warped`` N×L×C×h×w (default :meth:`warp_last_frame`).
    """

    def __init__(
        self,
        cfg: DynamicsConfig,
        latent_shape: tuple[int, int, int],
        history: int,
        horizon: int,
        embedding_dim: int,
        image_size: int,
    ):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise InputError(f"dynamics.variant={cfg.variant!r}; expected one of {VARIANTS}")
        c, h, w = latent_shape
        p = cfg.patch_size
        if h % p or w % p:
            raise InputError(f"dynamics.patch_size={p} must divide the latent size {h}×{w}")
        if cfg.flow_warp not in FLOW_WARPS:
            raise InputError(f"dynamics.flow_warp={cfg.flow_warp!r}; expected one of {FLOW_WARPS}")
        if cfg.flow_warp != "none" and cfg.variant == "noflow":
            raise InputError(
                f"dynamics.flow_warp={cfg.flow_warp!r} needs the flow: not with variant 'noflow'"
            )
        if cfg.flow_warp == "residual" and cfg.residual:
            raise InputError(
                "dynamics.flow_warp='residual' diffuses the residual over the warped latents: set residual=false"
            )
        if cfg.depth < 2 or cfg.depth % 2:
            raise InputError(f"dynamics.depth={cfg.depth}: expected an even number >= 2 (spatial + temporal)")
        d = cfg.hidden
        self.variant = cfg.variant
        self.latent_shape = latent_shape
        self.history = history
        self.horizon = horizon
        self.patch_size = p
        self.learn_sigma = cfg.learn_sigma
        self.flow_warp = cfg.flow_warp
        self.image_size = image_size
        self.grid = (h // p, w // p)
        self.patch = PatchEmbed(c if cfg.flow_warp == "none" else 2 * c, d, p)
        self.register_buffer("pos_space", sincos_embed_2d(*self.grid, d), persistent=False)
        self.register_buffer(
            "pos_time", sincos_embed_1d(torch.arange(history + horizon), d), persistent=False
        )
        self.t_embed = Mlp(d, mlp_ratio=1.0)
        self.lang_embed = Mlp(embedding_dim, mlp_ratio=d / embedding_dim, out_dim=d)
        self.null_lang = nn.Parameter(torch.zeros(embedding_dim))
        self.view_embed = nn.Embedding(cfg.max_views, d)
        nn.init.normal_(self.view_embed.weight, std=0.02)
        self.flow = None
        if cfg.variant != "noflow":
            self.flow = FlowTokenizer(horizon, image_size, cfg.point_freqs, d)
        if cfg.variant == "flip":
            self.null_flow = nn.Parameter(torch.randn(1, 1, d) * 0.02)  # always attendable (CFG, no points)
        elif cfg.variant == "sc":
            self.null_flow = nn.Parameter(torch.zeros(d))
            self.flow_to_cond = nn.Linear(d, d)
        cross = cfg.variant == "flip"  # in the spatial blocks (even index): each frame reads the flow tokens
        self.blocks = nn.ModuleList(
            [
                AdaLNZeroBlock(
                    d, cfg.heads, d, cfg.mlp_ratio, cross_attention=cross and i % 2 == 0, context_dim=d
                )
                for i in range(cfg.depth)
            ]
        )
        self.out_channels = c * (2 if cfg.learn_sigma else 1)
        self.final = AdaLNZeroFinalLayer(d, d, p * p * self.out_channels)

    def condition(
        self,
        timesteps: torch.Tensor,
        language: torch.Tensor,
        view: torch.Tensor,
        points: torch.Tensor | None,
        visible: torch.Tensor | None,
        drop_cond: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Conditioning vector c (N×D), cross-attention context (N×(K+1)×D) and its mask (N×(K+1))."""
        n = timesteps.shape[0]
        drop = torch.zeros(n, dtype=torch.bool, device=timesteps.device) if drop_cond is None else drop_cond
        lang = torch.where(drop[:, None], self.null_lang.to(language.dtype), language)
        c = self.t_embed(sincos_embed_1d(timesteps, self.pos_time.shape[-1])) + self.lang_embed(lang)
        c = c + self.view_embed(view)
        context = mask = None
        if self.flow is not None:
            if points is None or visible is None:
                raise InputError(f"dynamics variant {self.variant!r} needs flow points and visibility")
            tokens = self.flow(points, visible)  # N×K×D
            if self.variant == "flip":
                context = torch.cat([self.null_flow.expand(n, 1, -1), tokens], dim=1)
                mask = torch.ones(context.shape[:2], dtype=torch.bool, device=context.device)
                mask[:, 1:] = ~drop[:, None]
            else:
                pooled = torch.where(drop[:, None], self.null_flow, tokens.mean(dim=1))
                c = c + self.flow_to_cond(pooled)
        return c, context, mask

    def warp_last_frame(
        self,
        history: torch.Tensor,
        points: torch.Tensor,
        visible: torch.Tensor,
        drop_cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The last of the history latents N×h×C×h'×w' warped by tracks N×L×K×2 (pixels) / N×L×K to each of
        the L future frames → N×L×C×h'×w'; the rows of ``drop_cond`` (N bool) get the unwarped last latent."""
        last = history[:, -1].float()
        points, visible = future_frame_tracks(points.float(), visible)
        warped = warp_by_tracks(last, points, visible, self.image_size)[:, 1:]
        if drop_cond is not None:
            warped = torch.where(drop_cond[:, None, None, None, None], last[:, None], warped)
        return warped

    def forward(
        self,
        noisy: torch.Tensor,
        history: torch.Tensor,
        timesteps: torch.Tensor,
        language: torch.Tensor,
        view: torch.Tensor,
        points: torch.Tensor | None = None,
        visible: torch.Tensor | None = None,
        drop_cond: torch.Tensor | None = None,
        warped: torch.Tensor | None = None,
    ) -> torch.Tensor:
        n, length = noisy.shape[:2]
        h = history.shape[1]
        if h != self.history or length != self.horizon:
            raise InputError(
                f"VideoDiT: got {h} history and {length} future frames; built for {self.history} and {self.horizon}"
            )
        c, context, mask = self.condition(timesteps, language, view, points, visible, drop_cond)
        history = history.to(noisy.dtype)
        if self.flow_warp != "none":
            if points is None or visible is None:
                raise InputError(f"dynamics.flow_warp={self.flow_warp!r} needs flow points and visibility")
            if warped is None:
                warped = self.warp_last_frame(history, points, visible, drop_cond)
            noisy = torch.cat([noisy, warped.to(noisy.dtype)], dim=2)  # the warp: C more channels
            history = torch.cat([history, torch.zeros_like(history)], dim=2)
        frames = torch.cat([history, noisy], dim=1)  # N×T×C'×h×w
        t_total = h + length
        x = self.patch(frames.flatten(0, 1))  # (N·T)×P×D
        p_tokens, d = x.shape[1:]
        x = x.view(n, t_total, p_tokens, d) + self.pos_space[None, None] + self.pos_time[None, :, None]
        for i, block in enumerate(self.blocks):
            if i % 2 == 0:  # spatial: the tokens of one frame
                xs = x.reshape(n * t_total, p_tokens, d)
                # the flow context once per clip: its keys / values serve all T frames' queries
                xs = block(xs, c.repeat_interleave(t_total, dim=0), context, mask, frames_per_context=t_total)
                x = xs.view(n, t_total, p_tokens, d)
            else:  # temporal: one location across frames
                xt = x.transpose(1, 2).reshape(n * p_tokens, t_total, d)
                xt = block(xt, c.repeat_interleave(p_tokens, dim=0))
                x = xt.view(n, p_tokens, t_total, d).transpose(1, 2)
        future = x[:, h:].reshape(n, length * p_tokens, d)
        out = self.final(future, c).reshape(n * length, p_tokens, -1)
        _, lh, lw = self.latent_shape
        out = unpatchify(out, self.patch_size, self.out_channels, lh, lw)
        return out.view(n, length, self.out_channels, lh, lw)


class VideoGenerator(nn.Module):
    """Autoencoder + denoiser + sampler; the module inside :class:`FlowConditionedVideoDiT`.

    ``forward(history_pixels, points, visible, language)`` → (future pixels B×L×V×3×H×W uint8,
    future latents B×L×V×C×h×w), with the config's default number of steps and guidance.
    """

    def __init__(
        self,
        cfg: DynamicsConfig,
        autoencoder: LatentAutoencoder,
        *,
        image_size: int,
        views: int,
        history: int,
        horizon: int,
        embedding_dim: int,
    ):
        super().__init__()
        if views > cfg.max_views:
            raise InputError(f"{views} views but dynamics.max_views={cfg.max_views}")
        self.cfg = cfg
        self.image_size = image_size
        self.views = views
        self.history = history
        self.horizon = horizon
        self.embedding_dim = embedding_dim
        self.autoencoder = autoencoder
        self.autoencoder.requires_grad_(False)
        self.latent_shape = autoencoder.latent_shape(image_size)
        self.denoiser = VideoDiT(cfg, self.latent_shape, history, horizon, embedding_dim, image_size)

    def train(self, mode: bool = True) -> VideoGenerator:
        super().train(mode)
        self.autoencoder.eval()  # frozen
        return self

    # -- input checks --------------------------------------------------------------------------------
    def check_history(self, pixels: torch.Tensor) -> None:
        s = self.image_size
        check_pixels(pixels, HISTORY_PIXELS, views=self.views, size=s)
        if pixels.dim() != 6 or tuple(pixels.shape[1:]) != (self.history, self.views, 3, s, s):
            raise InputError(
                f"{HISTORY_PIXELS}: expected B×{self.history}×{self.views}×3×{s}×{s} uint8, "
                f"got {tuple(pixels.shape)}"
            )

    def check_flow(
        self, points: torch.Tensor, visible: torch.Tensor, batch: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Validate B×V×L'×K×2 tracks (L' >= L) and return the first L steps."""
        if (
            points.dim() != 5
            or points.shape[0] != batch
            or points.shape[1] != self.views
            or points.shape[-1] != 2
        ):
            raise InputError(
                f"{FLOW_POINTS}: expected {batch}×{self.views}×L×K×2 (L >= {self.horizon}), got {tuple(points.shape)}"
            )
        if points.shape[2] < self.horizon:
            raise InputError(
                f"{FLOW_POINTS}: {points.shape[2]} flow steps, the model generates {self.horizon}"
            )
        check_finite(points, FLOW_POINTS)
        if visible.shape != points.shape[:-1]:
            raise InputError(
                f"{FLOW_VISIBLE}: expected shape {tuple(points.shape[:-1])}, got {tuple(visible.shape)}"
            )
        return points[:, :, : self.horizon].float(), visible[:, :, : self.horizon]

    # -- encoding ----------------------------------------------------------------------------------
    def encode_history(self, history_pixels: torch.Tensor) -> torch.Tensor:
        """History frames B×h×V×3×H×W uint8 → latents B×h×V×C×h'×w' (no grad)."""
        self.check_history(history_pixels)
        return self.autoencoder.encode_frames(history_pixels)

    def view_index(self, batch: int, device: torch.device) -> torch.Tensor:
        return torch.arange(self.views, device=device).repeat(batch)

    # -- sampling ----------------------------------------------------------------------------------
    def diffusion_base(self, history: torch.Tensor, warped: torch.Tensor | None) -> torch.Tensor | None:
        """What the diffused variable is the residual over (views folded): the warped latents ``warped``
        N×L×C×h×w with ``flow_warp="residual"``, the last history latent N×1×C×h×w with ``residual``, else None."""
        if self.cfg.flow_warp == "residual":
            if warped is None:
                raise InputError("dynamics.flow_warp='residual': the base needs the warped latents")
            return warped
        return history[:, -1:] if self.cfg.residual else None

    def _denoise(
        self,
        x,
        t,
        hist,
        lang,
        view,
        points,
        visible,
        guidance_scale: float,
        with_variance: bool = False,
        warped: torch.Tensor | None = None,
        alpha_bar: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Denoiser output at timestep ``t`` for N×L×C×h×w ``x``: the (guided) mean part N×L×C×h×w, or
        with ``with_variance`` the mean ++ the conditional variance channels N×L×C_out×h×w.

        ``warped``: the conditioning warp (:meth:`VideoDiT.warp_last_frame`). The guided unconditional branch
        reads the unwarped last latent instead; with ``flow_warp="residual"`` its diffused variable is over
        that base, so its input is moved there (``x + sqrt(alpha_bar) · (warped - last)``) and its output
        back (``alpha_bar``: the scheduler's ᾱ at ``t``)."""
        n, c = x.shape[0], self.latent_shape[0]
        ts = torch.full((n,), int(t), device=x.device, dtype=torch.long)
        if guidance_scale == 1.0:
            out = self.denoiser(x, hist, ts, lang, view, points, visible, warped=warped)
        else:
            both = lambda z: None if z is None else torch.cat([z, z])  # noqa: E731
            drop = torch.cat([torch.zeros(n, dtype=torch.bool), torch.ones(n, dtype=torch.bool)]).to(x.device)
            x_in, warp_in, shift = both(x), None, None
            if warped is not None:
                unwarped = hist[:, -1:].to(warped.dtype).expand_as(warped)
                warp_in = torch.cat([warped, unwarped])
                if self.cfg.flow_warp == "residual":
                    shift = warped - unwarped  # conditional base - unconditional base
                    x_in = torch.cat([x, x + alpha_bar.sqrt() * shift])
            out = self.denoiser(
                x_in,
                both(hist),
                both(ts),
                both(lang),
                both(view),
                both(points),
                both(visible),
                drop,
                warped=warp_in,
            )
            cond, uncond = out.chunk(2)
            uncond = uncond[:, :, :c]
            if shift is not None:
                uncond = self._rebase_output(uncond, shift, alpha_bar)
            guided = uncond + guidance_scale * (cond[:, :, :c] - uncond)
            out = torch.cat([guided, cond[:, :, c:]], dim=2) if with_variance else guided
        return out if with_variance else out[:, :, :c]

    def _rebase_output(self, out: torch.Tensor, shift: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
        """A denoiser output for the variable over one base → the output for the variable over a base
        ``shift`` higher (the clean variable is ``shift`` lower, the noise the same)."""
        kind = self.cfg.prediction_type
        if kind == "epsilon":
            return out
        if kind == "v_prediction":  # v = sqrt(ᾱ) ε - sqrt(1 - ᾱ) x0
            return out + (1 - alpha_bar).sqrt() * shift
        return out - shift  # sample: x0

    @torch.no_grad()
    def sample_latents(
        self,
        history_latents: torch.Tensor,
        points: torch.Tensor,
        visible: torch.Tensor,
        language: torch.Tensor,
        num_inference_steps: int,
        generator: torch.Generator | list[torch.Generator] | None = None,
        guidance_scale: float = 1.0,
        sampler: str | None = None,
    ) -> torch.Tensor:
        """Generate future latents B×L×V×C×h×w from history latents B×h×V×C×h×w and B×V×L×K×2 flows.

        ``generator``: one, or one per row (B; each row's views draw from it in turn), for the initial
        noise and DDPM's per-step noise. ``sampler``: one of :data:`SAMPLERS` (default ``cfg.sampler``).
        """
        if num_inference_steps < 1:
            raise InputError(f"num_inference_steps={num_inference_steps}: expected >= 1")
        b = history_latents.shape[0]
        device = history_latents.device
        c, lh, lw = self.latent_shape
        hist = fold_views(history_latents)
        lang = language.float().repeat_interleave(self.views, dim=0)
        view = self.view_index(b, device)
        pts = None if points is None else fold_views(points, time_dim=False)
        vis = None if visible is None else fold_views(visible, time_dim=False)
        warped = None
        if self.cfg.flow_warp != "none":  # once per call: every step and both guidance branches read it
            warped = self.denoiser.warp_last_frame(hist, pts, vis)
        scheduler = make_sampling_scheduler(self.cfg, sampler)
        scheduler.set_timesteps(num_inference_steps, device=device)
        alphas_cumprod = scheduler.alphas_cumprod.to(device)
        learned = scheduler.config.get("variance_type") == "learned_range"  # DDPM reads the variance
        noise = randn_tensor((b, self.views, self.horizon, c, lh, lw), generator=generator, device=device)
        x = noise.reshape(b * self.views, self.horizon, c, lh, lw) * scheduler.init_noise_sigma
        if isinstance(generator, list):
            generator = [g for g in generator for _ in range(self.views)]  # one per folded row
        for t in scheduler.timesteps:
            model_in = scheduler.scale_model_input(x, t)
            # index_select, not [t]: a tensor index is read back to the host on some devices
            alpha_bar = alphas_cumprod.index_select(0, t.reshape(1).to(device, torch.long))[0]
            out = self._denoise(
                model_in, t, hist, lang, view, pts, vis, guidance_scale, learned, warped, alpha_bar
            )
            x = _scheduler_step(scheduler, out, t, x, generator)
        return unfold_views(self.finish_sample(x, hist, warped), self.views)

    def finish_sample(
        self, x: torch.Tensor, history: torch.Tensor, warped: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Denoised diffusion variable (N×L×C×h×w, views folded) → future latents: adds the
        :meth:`diffusion_base` back (any sampler loop over :attr:`denoiser` must call this; ``warped``: the
        conditioning warp, needed with ``flow_warp="residual"``)."""
        base = self.diffusion_base(history, warped)
        return x if base is None else x + base

    def forward(
        self,
        history_pixels: torch.Tensor,
        points: torch.Tensor,
        visible: torch.Tensor,
        language: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        self.check_history(history_pixels)
        points, visible = self.check_flow(points, visible, history_pixels.shape[0])
        latents = self.sample_latents(
            self.encode_history(history_pixels),
            points,
            visible,
            language,
            self.cfg.num_inference_steps,
            guidance_scale=self.cfg.guidance_scale,
        )
        return self.autoencoder.decode_frames(latents), latents


class FlowConditionedVideoDiT(Pretrained, TensorDictModule):
    """FLIP's dynamics module as a TensorDictModule.

    in_keys:  ("history","pixels") B×h×V×3×H×W uint8, ("flow","points") B×V×L×K×2 (pixels),
              ("flow","visible") B×V×L×K bool, "language_embedding" B×E.
    out_keys: ("pred_future","pixels") B×L×V×3×H×W uint8 (frames t+1 .. t+L),
              ("pred_future","latents") B×L×V×C×h×w (the scaled latents they decode from).

    Calling it samples with ``cfg.num_inference_steps``; :meth:`generate` takes the number of steps, a
    generator (or one per row) and a guidance scale, and reuses ``history_encoding`` (from
    :meth:`encode_history`) or a ``("history","latents")`` entry when given.

    ``in_keys`` / ``out_keys`` (in the order above) move the inputs and outputs: e.g. ``in_keys=[HISTORY_PIXELS,
    PRED_FLOW_POINTS, PRED_FLOW_VISIBLE, LANGUAGE_EMBEDDING]`` generates from the action module's prediction.
    """

    def __init__(
        self,
        cfg: DynamicsConfig,
        autoencoder: LatentAutoencoder,
        *,
        image_size: int,
        views: int,
        history: int,
        horizon: int,
        embedding_dim: int,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        generator = VideoGenerator(
            cfg,
            autoencoder,
            image_size=image_size,
            views=views,
            history=history,
            horizon=horizon,
            embedding_dim=embedding_dim,
        )
        super().__init__(
            generator,
            in_keys=resolve_keys(in_keys, IN_KEYS, "FlowConditionedVideoDiT in_keys"),
            out_keys=resolve_keys(out_keys, OUT_KEYS, "FlowConditionedVideoDiT out_keys"),
        )

    def with_keys(
        self, in_keys: Sequence[NestedKey] | None = None, out_keys: Sequence[NestedKey] | None = None
    ) -> FlowConditionedVideoDiT:
        """The same network (shared parameters) reading ``in_keys`` / writing ``out_keys`` (None: unchanged)."""
        return with_keys(self, in_keys, out_keys)

    @property
    def generator(self) -> VideoGenerator:
        return self.module

    @property
    def denoiser(self) -> VideoDiT:
        return self.module.denoiser

    @property
    def autoencoder(self) -> LatentAutoencoder:
        return self.module.autoencoder

    def shape_config(self) -> dict[str, Any]:
        """The data shapes the module was built for (saved with checkpoints)."""
        g = self.module
        return {
            "image_size": g.image_size,
            "views": g.views,
            "history": g.history,
            "horizon": g.horizon,
            "embedding_dim": g.embedding_dim,
        }

    # -- save_pretrained / from_pretrained (flip_rl.modules.pretrained) ------------------------------
    pretrained_kind = "a dynamics"
    pretrained_keys = ("dynamics", "autoencoder", "autoencoder_architecture", "shapes")

    def pretrained_config(self) -> dict[str, Any]:
        """The dynamics and autoencoder sections (less their training settings), the autoencoder's diffusers
        architecture and the data shapes, as a checkpoint's record."""
        ae = self.autoencoder
        return {
            "dynamics": network_section(self.module.cfg),
            "autoencoder": network_section(ae.cfg),
            "autoencoder_architecture": ae.architecture,
            "shapes": self.shape_config(),
        }

    @classmethod
    def build_pretrained(cls, config: dict[str, Any], source: Path) -> FlowConditionedVideoDiT:
        """An untrained module and autoencoder of the saved config (the autoencoder from its architecture)."""
        dcfg = config_from_dict(DynamicsConfig, {**LEGACY_NETWORK_FIELDS, **config["dynamics"]})
        acfg = config_from_dict(AutoencoderConfig, config["autoencoder"])
        shapes = config["shapes"]
        ae = LatentAutoencoder(
            acfg, int(shapes["image_size"]), architecture=config["autoencoder_architecture"] or None
        )
        return build_dynamics_module(dcfg, ae, shapes)

    def encode_history(self, td: TensorDictBase) -> torch.Tensor:
        """History latents B×h×V×C×h'×w' of the history pixels (``in_keys[0]``); reuse them across candidates."""
        return self.module.encode_history(td.get(self.in_keys[0]))

    @torch.no_grad()
    def generate_latents(
        self,
        td: TensorDictBase,
        num_inference_steps: int | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        guidance_scale: float | None = None,
        history_encoding: torch.Tensor | None = None,
        sampler: str | None = None,
    ) -> torch.Tensor:
        """Sample the future latents B×L×V×C×h×w of every row of ``td`` (one batched call); writes nothing.

        ``num_inference_steps`` / ``guidance_scale``: default ``cfg``'s. ``generator``: one, or one per row.
        ``history_encoding``: latents from :meth:`encode_history` with one row per row of ``td`` (index
        them for candidates), or None to use ``td["history","latents"]`` or to encode the history pixels.
        ``sampler``: one of :data:`SAMPLERS` (default ``cfg.sampler``).
        """
        g = self.module
        pixels_key, points_key, visible_key, language_key = self.in_keys
        steps = g.cfg.num_inference_steps if num_inference_steps is None else int(num_inference_steps)
        scale = g.cfg.guidance_scale if guidance_scale is None else float(guidance_scale)
        b = td.batch_size[0]
        if history_encoding is None:
            history_encoding = td.get(HISTORY_LATENTS, None)
        if history_encoding is None:
            history_encoding = g.encode_history(td.get(pixels_key))
        c, lh, lw = g.latent_shape
        if history_encoding.shape != (b, g.history, g.views, c, lh, lw):
            raise InputError(
                f"history_encoding: expected {(b, g.history, g.views, c, lh, lw)}, got {tuple(history_encoding.shape)}"
            )
        points = visible = None
        if g.denoiser.flow is not None:
            points, visible = td.get(points_key, None), td.get(visible_key, None)
            if points is None or visible is None:
                raise InputError(
                    f"dynamics module: the input lacks {points_key if points is None else visible_key}"
                )
            points, visible = g.check_flow(points, visible, b)
        language = td.get(language_key)
        if language.shape != (b, g.embedding_dim):
            raise InputError(f"{language_key}: expected {b}×{g.embedding_dim}, got {tuple(language.shape)}")
        check_finite(language, language_key)
        if isinstance(generator, Sequence):
            generator = list(generator)
        return g.sample_latents(history_encoding, points, visible, language, steps, generator, scale, sampler)

    @torch.no_grad()
    def generate(
        self,
        td: TensorDictBase,
        num_inference_steps: int | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        guidance_scale: float | None = None,
        history_encoding: torch.Tensor | None = None,
        sampler: str | None = None,
    ) -> TensorDictBase:
        """Sample the next L frames for every row of ``td`` (one batched call); writes and returns ``td``.

        The arguments are :meth:`generate_latents`'; writes the latents at ``out_keys[1]`` and their decoded
        frames B×L×V×3×H×W uint8 at ``out_keys[0]``.
        """
        frames_key, latents_key = self.out_keys
        latents = self.generate_latents(
            td, num_inference_steps, generator, guidance_scale, history_encoding, sampler
        )
        td.set(latents_key, latents)
        td.set(frames_key, self.module.autoencoder.decode_frames(latents))
        return td

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        return self.generate(tensordict)


def build_dynamics_module(
    cfg: DynamicsConfig,
    autoencoder: LatentAutoencoder,
    shapes: dict[str, int],
    *,
    in_keys: Sequence[NestedKey] | None = None,
    out_keys: Sequence[NestedKey] | None = None,
) -> FlowConditionedVideoDiT:
    """Build the module from the config and the data shapes (see :meth:`FlowConditionedVideoDiT.shape_config`)."""
    return FlowConditionedVideoDiT(
        cfg,
        autoencoder,
        image_size=int(shapes["image_size"]),
        views=int(shapes["views"]),
        history=int(shapes["history"]),
        horizon=int(shapes["horizon"]),
        embedding_dim=int(shapes["embedding_dim"]),
        in_keys=in_keys,
        out_keys=out_keys,
    )


def load_dynamics_module(ckpt_dir: str | Path, device: str | torch.device = "cpu") -> FlowConditionedVideoDiT:
    """The dynamics module (and its autoencoder) of a checkpoint (its EMA weights) or of a pretrained
    directory, rebuilt from its saved config, in eval mode (:meth:`FlowConditionedVideoDiT.from_pretrained`)."""
    return FlowConditionedVideoDiT.from_pretrained(ckpt_dir, device)
