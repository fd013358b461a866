"""The LIV value module: ``V(s, g) = cos(psi_I(s), psi_L(g)) / (1 - gamma)``, where a state ``s`` is a clip.

psi_I encodes every frame of a clip with a small image encoder (a ConvNet or a ViT built from
:mod:`flip_rl.modules.blocks`, or any encoder registered with :func:`register_image_encoder`), pools the
clip's frame features (last frame, mean, or a small temporal transformer) and projects them to the LIV
latent. psi_L is an MLP over the (sentence-encoder) language embedding. Both latents are unit vectors, so
values lie in ``[-1/(1-gamma), 1/(1-gamma)]``.

The state at step t of a video is the clip of the ``clip_length`` frames ending at t (frames before the first
are the first frame repeated, as the store pads history). ``clip_length = 1`` is the original frame-level LIV.

:class:`LIVValue` is the TensorDictModule: it reads frames ``*B×T×V×3×H×W`` (uint8; floats are taken as
[0, 1]; any number of leading batch dims, none included) at ``in_key`` (default ``("pred_future", "pixels")``,
a generated clip during planning) and the language embedding ``*B×E``, and writes ``"state_value"``
``*B×1``. A clip longer than ``clip_length`` is scored by its last ``clip_length`` frames. It runs under
``torch.vmap`` and ``torch.compile``: the data-dependent checks (finite floats) are skipped there, and
everywhere with ``check_inputs=False``; the shape checks always run. For planning, embed the language once with :meth:`LIVValue.encode_language`
and pass the latent to :meth:`LIVValue.score`.

Pretrained weights: ``ValueConfig.pretrained_path`` names a local ``.safetensors`` or ``.pt`` state dict
loaded into the image encoder (keys filtered by ``pretrained_prefix``); nothing is downloaded. To use a
CLIP/LIV visual tower, register a factory that builds it (``register_image_encoder("clip_rn50", fn)``, the
module mapping ``N×3×H×W`` floats in [-1, 1] to ``N×frame_dim``) and set ``encoder="clip_rn50"``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from flip_rl.config import ValueConfig, config_from_dict
from flip_rl.data.schema import LANGUAGE_EMBEDDING, STATE_VALUE
from flip_rl.errors import InputError
from flip_rl.modules.blocks import PatchEmbed, Transformer, sincos_embed_1d, sincos_embed_2d
from flip_rl.modules.checks import check_finite, check_pixels
from flip_rl.modules.pretrained import Pretrained


def _is_traced(x: torch.Tensor) -> bool:
    """Whether ``x`` is being traced (vmap / grad transforms, torch.compile): no data-dependent Python there."""
    return torch.compiler.is_compiling() or torch._C._functorch.is_functorch_wrapped_tensor(x)


ImageEncoderFactory = Callable[[ValueConfig, int], nn.Module]
_ENCODERS: dict[str, ImageEncoderFactory] = {}


def register_image_encoder(name: str, factory: ImageEncoderFactory) -> None:
    """Make ``ValueConfig.encoder = name`` build ``factory(cfg, image_size)``.

    The built module maps images ``N×3×H×W`` float in [-1, 1] to features ``N×cfg.frame_dim``. This is the hook
    for a user's own pretrained visual tower (e.g. CLIP's), whose weights ``cfg.pretrained_path`` then loads.
    """
    _ENCODERS[name] = factory


class ConvFrameEncoder(nn.Module):
    """Small ConvNet: ``N×3×H×W`` → ``N×frame_dim``; one stride-2 conv + GroupNorm + SiLU per channel stage.

    The last feature map is pooled to 4×4 and flattened (not averaged), so where things are in the image
    stays in the feature: a manipulation value depends on it.
    """

    def __init__(self, channels: Sequence[int], frame_dim: int):
        super().__init__()
        if not channels:
            raise InputError("ValueConfig.conv_channels: expected at least one stage, got []")
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [
                nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=1),
                nn.GroupNorm(min(8, c), c),
                nn.SiLU(),
            ]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(4)
        self.proj = nn.Sequential(nn.Linear(c_in * 16, frame_dim), nn.LayerNorm(frame_dim), nn.GELU())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(self.convs(images)).flatten(1))


class ViTFrameEncoder(nn.Module):
    """Small ViT: patch embedding + fixed 2-D sin-cos positions + :class:`Transformer` → mean token → frame_dim."""

    def __init__(self, image_size: int, patch_size: int, dim: int, depth: int, heads: int, frame_dim: int):
        super().__init__()
        if image_size % patch_size:
            raise InputError(
                f"ValueConfig.patch_size={patch_size}: the image size {image_size} must be divisible by it"
            )
        grid = image_size // patch_size
        self.patch = PatchEmbed(3, dim, patch_size)
        self.register_buffer("pos", sincos_embed_2d(grid, grid, dim)[None], persistent=False)
        self.transformer = Transformer(dim, depth, heads)
        self.proj = nn.Sequential(nn.Linear(dim, frame_dim), nn.GELU())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        tokens = self.transformer(self.patch(images) + self.pos)
        return self.proj(tokens.mean(dim=1))


register_image_encoder("conv", lambda cfg, size: ConvFrameEncoder(cfg.conv_channels, cfg.frame_dim))
register_image_encoder(
    "vit",
    lambda cfg, size: ViTFrameEncoder(
        size, cfg.patch_size, cfg.vit_dim, cfg.vit_depth, cfg.vit_heads, cfg.frame_dim
    ),
)


class ClipPool(nn.Module):
    """Pools per-frame features of a clip ``B×c×F`` → ``B×F``: ``last`` frame, ``mean``, or ``transformer``."""

    MODES = ("last", "mean", "transformer")

    def __init__(self, mode: str, dim: int, depth: int, heads: int):
        super().__init__()
        if mode not in self.MODES:
            raise InputError(f"ValueConfig.clip_pool={mode!r}: expected one of {self.MODES}")
        self.mode = mode
        self.transformer = Transformer(dim, depth, heads) if mode == "transformer" else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.mode == "last":
            return features[:, -1]
        if self.mode == "mean":
            return features.mean(dim=1)
        c = features.shape[1]
        pos = sincos_embed_1d(torch.arange(c, device=features.device), features.shape[-1])
        return self.transformer(features + pos.to(features.dtype)).mean(dim=1)


def _load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.exists():
        raise InputError(f"ValueConfig.pretrained_path={str(path)!r}: no such file")
    if path.suffix == ".safetensors":
        return load_file(str(path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(
            f"ValueConfig.pretrained_path={str(path)!r}: not a .safetensors file nor a torch state dict ({e})"
        ) from e
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(
            f"ValueConfig.pretrained_path={str(path)!r}: expected a state dict, got {type(state)}"
        )
    return state


class LIVNetwork(nn.Module):
    """psi_I (frame encoder → clip pool → projection) and psi_L (language MLP), and the LIV value.

    Args:
        cfg: :class:`~flip_rl.config.ValueConfig`.
        image_size: H = W of the frames, pixels.
        embedding_dim: E, width of the language embedding.
        check_inputs: check that float frames and embeddings are finite (skipped under vmap / compile).
    """

    def __init__(self, cfg: ValueConfig, image_size: int, embedding_dim: int, check_inputs: bool = True):
        super().__init__()
        if cfg.clip_length < 1:
            raise InputError(f"ValueConfig.clip_length={cfg.clip_length}: expected >= 1")
        if not 0.0 <= cfg.gamma < 1.0:
            raise InputError(f"ValueConfig.gamma={cfg.gamma}: expected 0 <= gamma < 1")
        if cfg.encoder not in _ENCODERS:
            raise InputError(
                f"ValueConfig.encoder={cfg.encoder!r}: expected one of {sorted(_ENCODERS)} "
                "(or a name given to flip_rl.modules.value.register_image_encoder)"
            )
        self.cfg = cfg
        self.check_inputs = check_inputs
        self.clip_length = cfg.clip_length
        self.gamma = cfg.gamma
        self.view = cfg.view
        self.image_size = image_size
        self.embedding_dim = embedding_dim
        self.frame_encoder = _ENCODERS[cfg.encoder](cfg, image_size)
        if cfg.pretrained_path:
            self.load_pretrained_encoder(cfg.pretrained_path, cfg.pretrained_prefix)
        if cfg.freeze_encoder:
            self.frame_encoder.requires_grad_(False)
        self.pool = ClipPool(cfg.clip_pool, cfg.frame_dim, cfg.pool_depth, cfg.pool_heads)
        self.image_head = nn.Linear(cfg.frame_dim, cfg.embed_dim)
        self.language_head = nn.Sequential(
            nn.Linear(embedding_dim, cfg.language_hidden),
            nn.GELU(),
            nn.Linear(cfg.language_hidden, cfg.embed_dim),
        )

    @property
    def value_scale(self) -> float:
        """1 / (1 - gamma): values lie in ``[-value_scale, value_scale]``."""
        return 1.0 / (1.0 - self.gamma)

    def load_pretrained_encoder(self, path: str | Path, prefix: str = "") -> None:
        """Load a local state dict into the image encoder (keys starting with ``prefix``, prefix stripped)."""
        state = _load_state_dict(path)
        if prefix:
            state = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            if not state:
                raise InputError(f"ValueConfig.pretrained_prefix={prefix!r}: no key of {path} starts with it")
        try:
            self.frame_encoder.load_state_dict(state)
        except RuntimeError as e:
            raise InputError(
                f"ValueConfig.pretrained_path={str(path)!r}: weights do not fit the {type(self.frame_encoder).__name__} "
                f"image encoder ({e}); register a matching encoder with register_image_encoder"
            ) from e

    # -- inputs ------------------------------------------------------------------------------------
    def _checks_data(self, x: torch.Tensor) -> bool:
        """Whether to run the data-dependent checks on ``x`` (not when disabled or traced)."""
        return self.check_inputs and not _is_traced(x)

    def _images(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (or [0, 1] float) images ``...×3×H×W`` → float in [-1, 1]."""
        if (
            frames.shape[-3] != 3
            or frames.shape[-1] != self.image_size
            or frames.shape[-2] != self.image_size
        ):
            raise InputError(
                f"value frames: expected ...×3×{self.image_size}×{self.image_size} images, got {tuple(frames.shape)}"
            )
        if self._checks_data(frames):
            check_pixels(frames, "value frames", size=self.image_size, allow_float=True)
        elif frames.dtype != torch.uint8 and not frames.is_floating_point():
            raise InputError(f"value frames: expected dtype uint8 (or float), got {frames.dtype}")
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        return x * 2.0 - 1.0

    def select_clip(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames ``B×T×V×3×H×W`` → the state clip ``B×c×3×H×W`` of view ``cfg.view``: the last c frames.

        A clip shorter than c is padded at its start with its first frame.
        """
        if frames.dim() != 6:
            raise InputError(f"value frames: expected B×T×V×3×H×W, got shape {tuple(frames.shape)}")
        if not 0 <= self.view < frames.shape[2]:
            raise InputError(f"ValueConfig.view={self.view}: the frames have {frames.shape[2]} view(s)")
        frames = frames[:, :, self.view]
        c, t = self.clip_length, frames.shape[1]
        if t >= c:
            return frames[:, t - c :]
        pad = frames[:, :1].expand(-1, c - t, *frames.shape[2:])
        return torch.cat([pad, frames], dim=1)

    # -- psi_I / psi_L -----------------------------------------------------------------------------
    def frame_features(self, images: torch.Tensor) -> torch.Tensor:
        """Images ``N×3×H×W`` (uint8) → per-frame features ``N×frame_dim``."""
        return self.frame_encoder(self._images(images))

    def latent_from_features(self, features: torch.Tensor) -> torch.Tensor:
        """Per-frame features of clips ``B×c×F`` → unit LIV latents ``B×D``."""
        return F.normalize(self.image_head(self.pool(features)), dim=-1)

    def encode_clips(self, clips: torch.Tensor) -> torch.Tensor:
        """State clips ``B×c×3×H×W`` (one view) → unit image latents ``B×D`` (psi_I)."""
        return self.encode_clip_set(clips, [torch.arange(clips.shape[1])])[0]

    def encode_clip_set(self, frames: torch.Tensor, clips: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """Encode several clips that share frames with one encoder pass.

        Args:
            frames: ``B×N×3×H×W`` frames of one view.
            clips: index tensors (each of length c) into the N frames, one per clip.
        Returns:
            one unit latent ``B×D`` per clip. Only the frames the clips use are encoded (with ``last`` pooling,
            only each clip's last frame).
        """
        b, n = frames.shape[:2]
        if self.pool.mode == "last":
            clips = [idx[-1:] for idx in clips]
        used = sorted({int(i) for idx in clips for i in idx})
        where = {f: k for k, f in enumerate(used)}
        feats = self.frame_features(frames[:, used].flatten(0, 1)).view(b, len(used), -1)
        out = []
        for idx in clips:
            local = torch.tensor([where[int(i)] for i in idx], device=feats.device)
            out.append(self.latent_from_features(feats[:, local]))
        return out

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames ``B×T×V×3×H×W`` → unit image latents ``B×D`` of their state clip."""
        return self.encode_clips(self.select_clip(frames))

    def encode_language(self, language_embedding: torch.Tensor) -> torch.Tensor:
        """Language embeddings ``B×E`` (or tokens ``B×T_g×E``, mean-pooled) → unit latents ``B×D`` (psi_L)."""
        if language_embedding.dim() == 3:
            language_embedding = language_embedding.mean(dim=1)
        if language_embedding.dim() != 2 or language_embedding.shape[-1] != self.embedding_dim:
            raise InputError(
                f"language_embedding: expected B×{self.embedding_dim} (or B×T_g×{self.embedding_dim}), "
                f"got {tuple(language_embedding.shape)}"
            )
        if self._checks_data(language_embedding):
            check_finite(language_embedding, LANGUAGE_EMBEDDING)
        return F.normalize(self.language_head(language_embedding.float()), dim=-1)

    def value_from_latents(self, image_latent: torch.Tensor, goal_latent: torch.Tensor) -> torch.Tensor:
        """``cos(image, goal) / (1 - gamma)`` of unit latents ``B×D`` → ``B``."""
        return (image_latent * goal_latent).sum(-1).clamp(-1.0, 1.0) * self.value_scale

    # -- scoring -----------------------------------------------------------------------------------
    def score(
        self,
        frames: torch.Tensor,
        language_embedding: torch.Tensor | None = None,
        *,
        language_latent: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Value ``B`` of clips ``B×T×V×3×H×W``; give the language embedding ``B×E`` or its latent ``B×D``.

        A latent of batch 1 is broadcast over the clips (embed the instruction once, score many candidates).
        """
        if language_latent is None:
            if language_embedding is None:
                raise InputError("score: give language_embedding (B×E) or language_latent (B×D)")
            language_latent = self.encode_language(language_embedding)
        image_latent = self.encode_frames(frames)
        if language_latent.shape[0] == 1 and image_latent.shape[0] != 1:
            language_latent = language_latent.expand(image_latent.shape[0], -1)
        if language_latent.shape[0] != image_latent.shape[0]:
            raise InputError(
                f"score: {image_latent.shape[0]} clips but {language_latent.shape[0]} language latents"
            )
        return self.value_from_latents(image_latent, language_latent)

    def forward(self, frames: torch.Tensor, language_embedding: torch.Tensor) -> torch.Tensor:
        """Values ``*B×1`` of clips ``*B×T×V×3×H×W`` under language embeddings ``*B×E`` (or tokens ``*B×T_g×E``).

        Any number of leading batch dims ``*B`` (none included); the language is broadcast over them.
        """
        if frames.dim() < 5:
            raise InputError(f"value frames: expected *B×T×V×3×H×W, got shape {tuple(frames.shape)}")
        batch = frames.shape[:-5]
        lang_dims = language_embedding.dim() - len(batch)
        lead = language_embedding.shape[: len(batch)]
        if lang_dims not in (1, 2) or any(a not in (b, 1) for a, b in zip(lead, batch, strict=True)):
            raise InputError(
                f"language_embedding: expected *B×{self.embedding_dim} (or *B×T_g×{self.embedding_dim}) with "
                f"*B = {tuple(batch)} (the frames' batch dims), got {tuple(language_embedding.shape)}"
            )
        tail = language_embedding.shape[-lang_dims:]
        language = language_embedding.expand(*batch, *tail).reshape(-1, *tail)
        value = self.score(frames.reshape(-1, *frames.shape[-5:]), language)
        return value.reshape(*batch, 1)

    @torch.no_grad()
    def value_curve(
        self, episode_frames: torch.Tensor, language_embedding: torch.Tensor, batch_size: int = 64
    ) -> torch.Tensor:
        """Value of every state of one video: frames ``T×3×H×W`` (one view) or ``T×V×3×H×W`` → ``T``.

        Each frame is encoded once; the state at t is the clip of the c frames ending at t (start padded).
        """
        if episode_frames.dim() == 5:
            episode_frames = episode_frames[:, self.view]
        if episode_frames.dim() != 4:
            raise InputError(
                f"value_curve: expected frames T×3×H×W or T×V×3×H×W, got {tuple(episode_frames.shape)}"
            )
        device = next(self.parameters()).device
        t = episode_frames.shape[0]
        feats = torch.cat(
            [
                self.frame_features(episode_frames[i : i + batch_size].to(device))
                for i in range(0, t, batch_size)
            ]
        )
        c = self.clip_length
        idx = (torch.arange(t)[:, None] - (c - 1) + torch.arange(c)[None]).clamp(min=0).to(device)
        goal = self.encode_language(language_embedding.reshape(1, *language_embedding.shape[-1:]).to(device))
        values = [
            self.value_from_latents(self.latent_from_features(feats[idx[i : i + batch_size]]), goal)
            for i in range(0, t, batch_size)
        ]
        return torch.cat(values).cpu()


class LIVValue(Pretrained, TensorDictModule):
    """TensorDictModule around :class:`LIVNetwork`: reads frames and language, writes ``"state_value"`` ``*B×1``.

    Batch-agnostic (any leading batch dims of the TensorDict) and vmap-safe, so it can be the value network
    of TorchRL's value estimators and ``MPPIPlanner``.

    Args:
        cfg: :class:`~flip_rl.config.ValueConfig`.
        image_size: H = W, pixels.
        embedding_dim: E of the language embedding.
        in_key: frames ``*B×T×V×3×H×W`` (default ``cfg.in_key``, ``("pred_future", "pixels")``).
        language_key: the language embedding ``*B×E``.
        out_key: where the value goes.
        check_inputs: check that float frames and embeddings are finite (never under vmap / compile).
    """

    def __init__(
        self,
        cfg: ValueConfig,
        image_size: int,
        embedding_dim: int,
        in_key: NestedKey | None = None,
        language_key: NestedKey = LANGUAGE_EMBEDDING,
        out_key: NestedKey = STATE_VALUE,
        check_inputs: bool = True,
    ):
        if in_key is None:
            in_key = tuple(cfg.in_key) if len(cfg.in_key) > 1 else cfg.in_key[0]
        super().__init__(
            LIVNetwork(cfg, image_size, embedding_dim, check_inputs),
            in_keys=[in_key, language_key],
            out_keys=[out_key],
        )

    @property
    def network(self) -> LIVNetwork:
        return self.module

    @property
    def clip_length(self) -> int:
        return self.module.clip_length

    @property
    def value_scale(self) -> float:
        return self.module.value_scale

    @property
    def frames_read(self) -> tuple[int, int]:
        """(clip length c, view v): :meth:`score` reads only the last c frames of view v."""
        return self.module.clip_length, self.module.view

    def encode_language(self, language_embedding: torch.Tensor) -> torch.Tensor:
        """``B×E`` → unit latents ``B×D``; reuse them in :meth:`score` (``language_latent=``)."""
        return self.module.encode_language(language_embedding)

    def score(
        self,
        frames: torch.Tensor,
        language_embedding: torch.Tensor | None = None,
        *,
        language_latent: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Value ``B`` of clips ``B×T×V×3×H×W`` (see :meth:`LIVNetwork.score`)."""
        return self.module.score(frames, language_embedding, language_latent=language_latent)

    def value_curve(
        self, episode_frames: torch.Tensor, language_embedding: torch.Tensor, batch_size: int = 64
    ) -> torch.Tensor:
        """Values ``T`` of every state of one video (see :meth:`LIVNetwork.value_curve`)."""
        return self.module.value_curve(episode_frames, language_embedding, batch_size)

    # -- save_pretrained / from_pretrained (flip_rl.modules.pretrained) ------------------------------
    pretrained_kind = "a value-module"
    pretrained_keys = ("value", "image_size", "embedding_dim")

    def pretrained_config(self) -> dict[str, Any]:
        """The ValueConfig less its training settings (and ``pretrained_path``: the weights hold it), H, E."""
        net = self.module
        value = dataclasses.asdict(net.cfg)
        value.pop("train")
        value["pretrained_path"] = None
        return {"value": value, "image_size": net.image_size, "embedding_dim": net.embedding_dim}

    @classmethod
    def build_pretrained(cls, config: dict[str, Any], source: Path) -> LIVValue:
        """An untrained :class:`LIVValue` of the saved config (no ``pretrained_path`` read: the weights hold it)."""
        value = dict(config["value"])
        value["pretrained_path"] = None
        vcfg = config_from_dict(ValueConfig, value)
        return cls(vcfg, int(config["image_size"]), int(config["embedding_dim"]))


def build_value_module(vcfg: ValueConfig, image_size: int, embedding_dim: int) -> LIVValue:
    """A fresh :class:`LIVValue` for frames of ``image_size`` and language embeddings of ``embedding_dim``."""
    return LIVValue(vcfg, image_size, embedding_dim)


def load_value_module(ckpt_dir: str | Path, device: str | torch.device = "cpu") -> LIVValue:
    """The :class:`LIVValue` of a checkpoint (its EMA weights) or of a pretrained directory, rebuilt from its
    saved config, in eval mode (:meth:`LIVValue.from_pretrained`).

    ``ckpt_dir`` is a run directory (holding ``ckpt/``), a checkpoint directory (holding ``latest``), one
    ``step_*`` checkpoint or a directory written by :meth:`LIVValue.save_pretrained`.
    """
    return LIVValue.from_pretrained(ckpt_dir, device)
