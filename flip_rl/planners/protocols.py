"""What :class:`~flip_rl.planners.world_model.FlipWorldModel` calls: one small typed protocol per capability.

    FlowProposer         the action module      propose flows
    HistoryEncoder       the dynamics module    encode a history once (reused by its candidates)
    ClipGenerator        the dynamics module    sample a clip given flows, with an explicit sampler
    LatentClipGenerator  a latent dynamics one  sample latents only, decode them with its autoencoder
    FrameDecoder         its autoencoder        latents → frames
    ClipScorer           the value module       score clips (language embedded once per row)

The world model calls these methods and nothing else, so any object that satisfies them (a real module or a
hand-written stand-in) can be planned with. All protocols are ``runtime_checkable``: ``isinstance`` checks
that the members exist (not their signatures).

Shapes: R rows, N samples per row, h history frames, L future frames (the flow's steps), V views, K query
points, H×W pixels, E language-embedding width, D a language latent's width, C×h'×w' a frame's latent.
Flows and query points are in pixels, (u, v) = (column, row); frames are uint8 in [0, 255].

``generator`` is ``None``, one ``torch.Generator`` or a list with one generator per output row (diffusers'
``randn_tensor`` convention): per-row generators make a row's noise independent of the rows beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

GeneratorArg = torch.Generator | Sequence[torch.Generator] | None


@runtime_checkable
class FlowProposer(Protocol):
    """The action module: proposes flows from a history, query points and language.

    ``in_keys``: where :meth:`generate` reads the history pixels, the query points and the language
    embedding, in that order.
    """

    in_keys: Sequence[NestedKey]

    def generate(
        self, tensordict: TensorDictBase, num_samples: int, /, generator: GeneratorArg = None
    ) -> torch.Tensor:
        """``num_samples`` flows per row: R×N×V×L×K×2 float, pixels (step 0 is the query point).

        ``tensordict`` (batch R) holds the history R×h×V×3×H×W uint8, the query points R×V×1×K×2 and the
        language R×E at ``in_keys``. ``generator``: a list holds R·N generators, row-major (r, n) → r·N + n.
        """
        ...


@runtime_checkable
class HistoryEncoder(Protocol):
    """The dynamics module's history encoder: computed once per history, reused by its candidate flows.

    ``in_keys``: history pixels, flow points, flow visibility, language embedding (as :class:`ClipGenerator`).
    """

    in_keys: Sequence[NestedKey]

    def encode_history(self, tensordict: TensorDictBase, /) -> Any:
        """The encoding of each row's history (``in_keys[0]``, R×h×V×3×H×W uint8; the language R×E is at
        ``in_keys[3]``): a tensor, a TensorDict or a tuple / dict of them with R rows (the planner selects
        rows of it), or ``None``; :meth:`ClipGenerator.generate` takes it as ``history_encoding``."""
        ...


@runtime_checkable
class ClipGenerator(Protocol):
    """The dynamics module's sampler: the next L frames of each row given its flow.

    ``in_keys``: history pixels, flow points, flow visibility, language embedding; ``out_keys[0]``: where
    :meth:`generate` writes the frames.
    """

    in_keys: Sequence[NestedKey]
    out_keys: Sequence[NestedKey]

    def generate(
        self,
        tensordict: TensorDictBase,
        num_inference_steps: int,
        /,
        generator: GeneratorArg = None,
        *,
        history_encoding: Any = None,
        sampler: str | None = None,
    ) -> TensorDictBase:
        """Sample every row of ``tensordict`` (batch R) in one call; writes and returns it.

        Inputs at ``in_keys``: history R×h×V×3×H×W uint8, flows R×V×L×K×2 (pixels), visibility R×V×L×K
        bool, language R×E. ``history_encoding``: :meth:`HistoryEncoder.encode_history` of these rows (or
        ``None``: encode here). ``sampler``: a name of the module's samplers (``None``: its default).
        Output at ``out_keys[0]``: frames R×L×V×3×H×W uint8.
        """
        ...


@runtime_checkable
class DynamicsModel(HistoryEncoder, ClipGenerator, Protocol):
    """A dynamics module as the planner needs it: :class:`HistoryEncoder` and :class:`ClipGenerator`."""


@runtime_checkable
class FrameDecoder(Protocol):
    """An autoencoder's decoder: latents of frames → frames."""

    def decode_frames(self, latents: torch.Tensor, /) -> torch.Tensor:
        """Latents ...×C×h'×w' → frames ...×3×H×W uint8."""
        ...


@runtime_checkable
class LatentClipGenerator(DynamicsModel, Protocol):
    """A latent dynamics module: samples latents (decoded only where needed) and decodes them.

    ``autoencoder`` decodes the latents; ``denoiser`` is the network evaluated once per sampling step (the
    planner times it, and compiles it with ``compile=True``).
    """

    autoencoder: FrameDecoder
    denoiser: nn.Module

    def generate_latents(
        self,
        tensordict: TensorDictBase,
        num_inference_steps: int,
        /,
        generator: GeneratorArg = None,
        *,
        history_encoding: Any = None,
        sampler: str | None = None,
    ) -> torch.Tensor:
        """As :meth:`ClipGenerator.generate`, but returns the latents R×L×V×C×h'×w' (nothing written)."""
        ...


@runtime_checkable
class ClipScorer(Protocol):
    """The value module: the value of a clip under a language instruction.

    ``frames_read``: ``(c, v)`` when :meth:`score` reads only the last c frames of view v (the planner then
    decodes only those), ``None`` when it may read any frame.
    """

    frames_read: tuple[int, int] | None

    def encode_language(self, language_embedding: torch.Tensor, /) -> torch.Tensor:
        """Language embeddings R×E → language latents R×D (embed once, score many clips)."""
        ...

    def score(
        self,
        frames: torch.Tensor,
        language_embedding: torch.Tensor | None = None,
        /,
        *,
        language_latent: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Values R (float) of clips R×T×V×3×H×W uint8 under language embeddings R×E or their latents R×D."""
        ...


def protocol_members(protocol: type) -> list[str]:
    """The public attribute and method names a protocol requires (its bases' included)."""
    names: set[str] = set()
    for base in protocol.__mro__:
        if base is object:
            continue
        names |= {n for n in vars(base) if not n.startswith("_")}
        names |= {n for n in getattr(base, "__annotations__", {}) if not n.startswith("_")}
    return sorted(names)


def missing_members(obj: object, protocol: type) -> list[str]:
    """The members of ``protocol`` that ``obj`` lacks (empty: ``isinstance(obj, protocol)`` holds)."""
    return [n for n in protocol_members(protocol) if not hasattr(obj, n)]
