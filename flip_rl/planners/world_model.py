"""FLIP's world model for planning: the action, dynamics and value modules behind one small interface.

This is the ONE place that calls the modules; the env, the planners, the eval and the benchmark only use
:class:`FlipWorldModel`:

    propose(history, query, language, num_samples, generator) -> flows    R×N×V×L×K×2 float32 (pixels)
    imagine(history, flows, language, generator, history_index) -> clip   R'×L×V×3×H×W uint8
    score(clip, language) -> value                                       R'  float32

``history`` is R×h×V×3×H×W uint8, ``query`` R×V×K×2 (the grid, pixel units), ``language`` R×E.
``generator`` is ``None``, one ``torch.Generator``, or a list with one generator per *output row*
(diffusers' ``randn_tensor`` convention): with per-row generators a row's randomness does not depend
on which other rows share the call, so a batched planner and a per-candidate loop draw identical noise.

The modules are called through the protocols of :mod:`flip_rl.planners.protocols` and nothing else: the
action module is a :class:`FlowProposer`, the dynamics module a :class:`DynamicsModel` (a
:class:`HistoryEncoder` and a :class:`ClipGenerator`; a :class:`LatentClipGenerator` also samples latents,
decoded only where needed), the value module a :class:`ClipScorer`.

Speed levers live here too: the history (and language) encodings are computed once per beam and reused
by its A candidates; autocast (bf16/fp16) and ``torch.compile`` of the dynamics module's denoiser are options.

The modules handed in stay the caller's: every call runs under ``torch.no_grad()`` with the called module in
eval mode for that call only (its prior train/eval mode is restored after), and nothing is frozen, so a module
can be trained between planning calls. Only ``compile=True`` changes them (their networks are compiled).
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from flip_rl.errors import InputError
from flip_rl.modules.action import visible_in_image
from flip_rl.modules.dynamics import SAMPLERS
from flip_rl.planners.protocols import (
    ClipScorer,
    DynamicsModel,
    FlowProposer,
    GeneratorArg,
    LatentClipGenerator,
    missing_members,
)

__all__ = ["FlipWorldModel", "GeneratorArg", "eval_mode", "generators_from_seeds", "visible_from_flow"]

_AMP_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def generators_from_seeds(seeds: torch.Tensor, device: torch.device | str = "cpu") -> list[torch.Generator]:
    """One ``torch.Generator`` per integer seed (any shape, flattened row-major)."""
    return [torch.Generator(device=device).manual_seed(int(s)) for s in seeds.reshape(-1).tolist()]


def visible_from_flow(flows: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Visibility of predicted tracks ``...×2`` (u, v pixels): inside the image → ``...`` bool."""
    return visible_in_image(flows, height, width)


@contextlib.contextmanager
def eval_mode(module: Any) -> Iterator[None]:
    """``module`` (and every submodule) in eval mode inside the block; each one's prior mode restored after.

    Anything but an ``nn.Module`` is left as it is."""
    if not isinstance(module, nn.Module):
        yield
        return
    modes = [(m, m.training) for m in module.modules()]
    module.eval()
    try:
        yield
    finally:
        for m, training in modes:
            m.training = training


class FlipWorldModel(nn.Module):
    """The three FLIP modules bundled for planning (see the module docstring for the interface).

    Args:
        action: a :class:`~flip_rl.planners.protocols.FlowProposer`, ``generate(td, num_samples, generator)
            -> R×N×V×L×K×2``.
        dynamics: a :class:`~flip_rl.planners.protocols.DynamicsModel`, ``encode_history(td)`` once per
            history and ``generate(td, num_inference_steps, generator, history_encoding=, sampler=)`` writing
            R×L×V×3×H×W uint8 at ``out_keys[0]``; a :class:`~flip_rl.planners.protocols.LatentClipGenerator`
            is sampled as latents and decoded with its ``autoencoder``. The samplers (diffusers schedulers)
            live in the dynamics module.
        value: a :class:`~flip_rl.planners.protocols.ClipScorer`, ``encode_language(language R×E) -> R×D``
            and ``score(frames R×T×V×3×H×W uint8, language_latent=R×D) -> R``.
        num_inference_steps: sampling steps of the dynamics module.
        sampler: ``"ddim"`` (deterministic given the initial noise), ``"dpmsolver"``, or ``"ddpm"``
            (ancestral: fresh noise every step with the DiT's learned variance where it has one, what the
            official FLIP planner does, over 500 steps); passed to the dynamics module.
        amp_dtype: ``"none"``, ``"bf16"`` or ``"fp16"``: autocast around the module calls.
        compile: ``torch.compile`` in place the latent dynamics module's ``denoiser``, and the other
            modules (the ``nn.Module`` ones).

    The modules are neither frozen nor switched to eval mode in place (module docstring).
    """

    def __init__(
        self,
        action: FlowProposer,
        dynamics: DynamicsModel,
        value: ClipScorer,
        *,
        num_inference_steps: int = 10,
        sampler: str = "ddim",
        amp_dtype: str = "none",
        compile: bool = False,
    ) -> None:
        super().__init__()
        if amp_dtype not in _AMP_DTYPES:
            raise InputError(f"amp_dtype={amp_dtype!r}; expected one of {sorted(_AMP_DTYPES)}")
        if sampler not in SAMPLERS:
            raise InputError(f"sampler={sampler!r}; expected one of {SAMPLERS}")
        if num_inference_steps < 1:
            raise InputError(f"num_inference_steps={num_inference_steps}; expected >= 1")
        for name, mod, protocol in (
            ("action", action, FlowProposer),
            ("dynamics", dynamics, DynamicsModel),
            ("value", value, ClipScorer),
        ):
            missing = missing_members(mod, protocol)
            if missing:
                raise InputError(
                    f"the {name} module {type(mod).__name__} has no {', no '.join(missing)}: it must satisfy "
                    f"flip_rl.planners.protocols.{protocol.__name__}"
                )
        _check_keys("action", "in_keys", action.in_keys, 3)
        _check_keys("dynamics", "in_keys", dynamics.in_keys, 4)
        _check_keys("dynamics", "out_keys", dynamics.out_keys, 1)
        self.action = action
        self.dynamics = dynamics
        self.value = value
        self.num_inference_steps = num_inference_steps
        self.sampler = sampler
        self.amp_dtype = _AMP_DTYPES[amp_dtype]
        self._latent = isinstance(dynamics, LatentClipGenerator)
        self.cache_encodings = True  # history latents and language latents once per beam, not per candidate
        self.timings: dict[str, float] = defaultdict(float)  # seconds spent in each module
        self.calls: dict[str, int] = defaultdict(int)
        if compile:
            for mod in (action, dynamics, value):
                inner = dynamics.denoiser if mod is dynamics and self._latent else mod
                if isinstance(inner, nn.Module):
                    inner.compile()

    @property
    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        return torch.device("cpu")

    # -- bookkeeping ------------------------------------------------------------------------------------
    def reset_timings(self) -> None:
        self.timings.clear()
        self.calls.clear()

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    @contextlib.contextmanager
    def _timed(self, name: str) -> Iterator[None]:
        """One call of module ``name``: no grad, autocast, the module in eval mode for the call, timed."""
        module = getattr(self, name)
        self._sync()
        start = time.perf_counter()
        timers = self._time_denoiser() if name == "dynamics" and self._latent else contextlib.nullcontext()
        with torch.no_grad(), self._autocast(), eval_mode(module), timers:
            yield
        self._sync()
        self.timings[name] += time.perf_counter() - start
        self.calls[name] += 1

    @contextlib.contextmanager
    def _time_denoiser(self) -> Iterator[None]:
        """Inside the block, record the latent dynamics module's denoiser share of the dynamics time
        (``timings["denoise"]``, ``calls["denoise"]``) with forward hooks, removed after it."""
        starts: list[float] = []

        def pre(module, args):
            starts.append(time.perf_counter())

        def post(module, args, out):
            self._sync()
            self.timings["denoise"] += time.perf_counter() - starts.pop()
            self.calls["denoise"] += 1

        denoiser = self.dynamics.denoiser
        handles = [denoiser.register_forward_pre_hook(pre), denoiser.register_forward_hook(post)]
        try:
            yield
        finally:
            for h in handles:
                h.remove()

    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.amp_dtype)

    # -- the interface ----------------------------------------------------------------------------------
    def propose(
        self,
        history: torch.Tensor,
        query: torch.Tensor,
        language: torch.Tensor,
        num_samples: int,
        generator: GeneratorArg = None,
    ) -> torch.Tensor:
        """``num_samples`` flows per row from the action module: R×N×V×L×K×2 float32 (pixels).

        With a generator list it must hold R·N generators, row-major (row r, sample n) → r·N + n.
        """
        rows = history.shape[0]
        _check_generators(generator, rows * num_samples, "propose")
        inputs = (history, query[:, :, None], language)
        td = TensorDict(dict(zip(self.action.in_keys, inputs, strict=True)), batch_size=[rows])
        with self._timed("action"):
            flows = self.action.generate(td, num_samples, generator=_as_list(generator))
        return flows.float()

    @property
    def has_latents(self) -> bool:
        """Whether the dynamics module is a latent one (sample, then decode only what is needed)."""
        return self._latent

    def _dynamics_inputs(self, history, flows, language, generator, history_index) -> tuple:
        out_rows = flows.shape[0]
        if history_index is None:
            if history.shape[0] != out_rows:
                raise InputError(
                    f"imagine: history has {history.shape[0]} rows and flows {out_rows}; "
                    "pass history_index to map flows to histories"
                )
            history_index = torch.arange(out_rows, device=flows.device)
        _check_generators(generator, out_rows, "imagine")
        height, width = history.shape[-2:]
        pixels_key, points_key, visible_key, language_key = self.dynamics.in_keys
        td = TensorDict(
            {
                pixels_key: history[history_index],
                language_key: language[history_index],
                points_key: flows,
                visible_key: visible_from_flow(flows, height, width),
            },
            batch_size=[out_rows],
        )
        return td, history_index

    def _history_encoding(self, history, language, history_index):
        if not self.cache_encodings:  # re-encode the history for every candidate (benchmark baseline)
            history, language = history[history_index], language[history_index]
            history_index = torch.arange(history.shape[0], device=history.device)
        keys = self.dynamics.in_keys
        base = TensorDict({keys[0]: history, keys[3]: language}, batch_size=[history.shape[0]])
        return _index_rows(self.dynamics.encode_history(base), history_index)

    def imagine(
        self,
        history: torch.Tensor,
        flows: torch.Tensor,
        language: torch.Tensor,
        generator: GeneratorArg = None,
        history_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The next L frames for each flow: R'×L×V×3×H×W uint8.

        ``history`` R×h×V×3×H×W and ``language`` R×E are per *history row*; ``flows`` R'×V×L×K×2 per
        output row; ``history_index`` (R', int64, default ``arange(R)``) maps output rows to history rows,
        so A candidates of one beam share one history encoding (computed once).
        """
        if self._latent:
            return self.decode(self.imagine_latents(history, flows, language, generator, history_index))
        td, history_index = self._dynamics_inputs(history, flows, language, generator, history_index)
        with self._timed("dynamics"):
            encoding = self._history_encoding(history, language, history_index)
            out = self.dynamics.generate(
                td,
                self.num_inference_steps,
                generator=_as_list(generator),
                history_encoding=encoding,
                sampler=self.sampler,
            )
        return _to_uint8(out.get(self.dynamics.out_keys[0]))

    def imagine_latents(
        self,
        history: torch.Tensor,
        flows: torch.Tensor,
        language: torch.Tensor,
        generator: GeneratorArg = None,
        history_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Like :meth:`imagine`, but the latents R'×L×V×C×h×w, not decoded (see :meth:`decode`)."""
        if not self._latent:
            raise InputError(f"the dynamics module {type(self.dynamics).__name__} does not expose latents")
        td, history_index = self._dynamics_inputs(history, flows, language, generator, history_index)
        with self._timed("dynamics"):
            encoding = self._history_encoding(history, language, history_index)
            return self.dynamics.generate_latents(
                td,
                self.num_inference_steps,
                generator=_as_list(generator),
                history_encoding=encoding,
                sampler=self.sampler,
            )

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents ...×C×h×w of :meth:`imagine_latents` → uint8 frames ...×3×H×W.

        The decoder's share of the dynamics time is recorded as ``timings["decode"]``."""
        if not self._latent:
            raise InputError(f"the dynamics module {type(self.dynamics).__name__} does not expose latents")
        with self._timed("dynamics"):
            start = time.perf_counter()
            frames = self.dynamics.autoencoder.decode_frames(latents)
            self._sync()
            self.timings["decode"] += time.perf_counter() - start
            return _to_uint8(frames)

    def value_frames(self) -> tuple[int, int] | None:
        """(clip length c, view) of what the value module reads: the last c frames of one view (or None)."""
        reads = self.value.frames_read
        return None if reads is None else (int(reads[0]), int(reads[1]))

    def score_latents(
        self, latents: torch.Tensor, language: torch.Tensor, language_index: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Value of latent clips R'×L×V×C×h×w, decoding only the frames the value module reads."""
        reads = self.value_frames()
        if reads is None:
            return self.score(self.decode(latents), language, language_index)
        c, view = reads
        part = self.decode(latents[:, -c:, view])  # R'×c×3×H×W
        frames = part.new_zeros(part.shape[0], part.shape[1], latents.shape[2], *part.shape[2:])
        frames[:, :, view] = part  # the other views are never read
        return self.score(frames, language, language_index)

    def score(
        self, clip: torch.Tensor, language: torch.Tensor, language_index: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Value of each clip R'×T×V×3×H×W uint8 under its language → R' float32.

        ``language`` is R'×E, or R×E with ``language_index`` (R') mapping clips to rows: the language is
        then embedded once per row.
        """
        with self._timed("value"):
            if not self.cache_encodings and language_index is not None:
                language, language_index = language[language_index], None
            latent = self.value.encode_language(language)
            if language_index is not None:
                latent = latent[language_index]
            v = self.value.score(clip, language_latent=latent)
        return v.float().reshape(clip.shape[0])


def _check_keys(name: str, attr: str, keys: Sequence, count: int) -> None:
    """The module's ``in_keys`` / ``out_keys`` hold (at least, for out_keys) the keys the planner uses."""
    n = len(keys) if isinstance(keys, Sequence) else -1
    if n < count or (attr == "in_keys" and n != count):
        raise InputError(f"the {name} module's {attr} {keys!r}: expected {count} keys")


def _as_list(generator: GeneratorArg):
    """A generator list as a list (diffusers' convention), anything else unchanged."""
    if isinstance(generator, Sequence) and not isinstance(generator, torch.Generator):
        return list(generator)
    return generator


def _to_uint8(frames: torch.Tensor) -> torch.Tensor:
    if frames.dtype == torch.uint8:
        return frames
    return frames.float().round().clamp(0, 255).to(torch.uint8)


def _index_rows(encoding, index: torch.Tensor):
    """Select rows of a history encoding (a tensor, a TensorDict, or a tuple/dict of tensors)."""
    if isinstance(encoding, torch.Tensor | TensorDict):
        return encoding[index]
    if isinstance(encoding, dict):
        return {k: _index_rows(v, index) for k, v in encoding.items()}
    if isinstance(encoding, tuple | list):
        return type(encoding)(_index_rows(v, index) for v in encoding)
    return encoding  # shared by all rows (e.g. None)


def _check_generators(generator: GeneratorArg, rows: int, where: str) -> None:
    if isinstance(generator, Sequence) and len(generator) != rows:
        raise InputError(f"{where}: got {len(generator)} generators; expected one per output row ({rows})")
