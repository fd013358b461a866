"""Small deterministic stand-ins for the action, dynamics and value modules, and fixtures built on them.

They implement the protocols of :mod:`flip_rl.planners.protocols` (what
:class:`flip_rl.planners.world_model.FlipWorldModel` calls), draw their
noise with diffusers' ``randn_tensor`` (per-row generators honoured) and compute every output row from
that row alone, so batched and per-row calls agree bit for bit:

- action: each sample moves all points by a constant random velocity per step (a random direction).
- dynamics: each frame is the last history frame brightened by ``gain`` × the mean u-displacement of the
  flow at that step, plus a little noise: flows moving right make brighter clips.
- value: the mean brightness of the clip's last frame (in [0, 1]) + a language-dependent offset.
"""

from __future__ import annotations

import torch
from diffusers.utils.torch_utils import randn_tensor
from tensordict import TensorDict
from torch import nn

from flip_rl.data.schema import (
    FLOW_POINTS,
    FLOW_VISIBLE,
    HISTORY_PIXELS,
    LANGUAGE_EMBEDDING,
    PRED_FUTURE_PIXELS,
    grid_points,
)
from flip_rl.planners.world_model import FlipWorldModel
from flip_rl.planners.world_model_env import FlipWorldModelEnv

SHAPES = dict(history=2, views=2, image_size=16, horizon=3, num_points=4, embedding_dim=5)


class StandInAction(nn.Module):
    in_keys = (HISTORY_PIXELS, FLOW_POINTS, LANGUAGE_EMBEDDING)

    def __init__(self, horizon: int, speed: float = 1.5) -> None:
        super().__init__()
        self.horizon = horizon
        self.speed = nn.Parameter(torch.tensor(speed))

    def generate(self, td: TensorDict, num_samples: int, generator=None) -> torch.Tensor:
        query = td.get(FLOW_POINTS)[:, :, 0]  # B×V×K×2
        b, v, k, _ = query.shape
        if isinstance(generator, list) and len(generator) != b * num_samples:
            raise ValueError("one generator per output row expected")
        vel = randn_tensor((b * num_samples, 2), generator=generator) * self.speed  # (B·N)×2
        steps = torch.arange(self.horizon, dtype=torch.float32)
        disp = steps[None, :, None] * vel[:, None, :]  # (B·N)×L×2
        flow = query.repeat_interleave(num_samples, 0)[:, :, None] + disp[:, None, :, None, :]
        return flow.reshape(b, num_samples, v, self.horizon, k, 2)


class StandInDynamics(nn.Module):
    in_keys = (HISTORY_PIXELS, FLOW_POINTS, FLOW_VISIBLE, LANGUAGE_EMBEDDING)
    out_keys = (PRED_FUTURE_PIXELS,)

    def __init__(self, gain: float = 20.0, noise: float = 2.0) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(gain))
        self.noise = noise
        self.calls: list[int] = []  # rows per call, to check batching

    def encode_history(self, td: TensorDict) -> torch.Tensor:
        """The "encoding" is the history pixels themselves."""
        return td.get(HISTORY_PIXELS)

    def generate(
        self,
        td: TensorDict,
        num_inference_steps: int,
        generator=None,
        *,
        history_encoding: torch.Tensor | None = None,
        sampler: str | None = None,
    ) -> TensorDict:
        history = td.get(HISTORY_PIXELS) if history_encoding is None else history_encoding  # B×h×V×3×H×W
        flows = td.get(FLOW_POINTS)  # B×V×L×K×2
        assert td.get(FLOW_VISIBLE).shape == flows.shape[:-1]
        self.calls.append(history.shape[0])
        b, length = flows.shape[0], flows.shape[2]
        du = (flows[..., 0] - flows[:, :, :1, :, 0]).mean(dim=(1, 3))  # B×L, mean u-displacement
        last = history[:, -1].float()  # B×V×3×H×W
        noise = randn_tensor((b, length, *last.shape[1:]), generator=generator) * self.noise
        frames = last[:, None] + self.gain * du[:, :, None, None, None, None] + noise
        frames = frames.round().clamp(0, 255).to(torch.uint8)
        td.set(PRED_FUTURE_PIXELS, frames)
        return td


class StandInValue(nn.Module):
    frames_read = None  # the last frame of every view

    def __init__(self, embedding_dim: int) -> None:
        super().__init__()
        self.lang = nn.Parameter(torch.linspace(0, 0.01, embedding_dim))
        self.calls: list[int] = []

    def encode_language(self, language: torch.Tensor) -> torch.Tensor:
        """The "latent" is the embedding itself (D = E)."""
        return language

    def score(
        self,
        frames: torch.Tensor,
        language: torch.Tensor | None = None,
        *,
        language_latent: torch.Tensor | None = None,
    ) -> torch.Tensor:
        self.calls.append(frames.shape[0])
        latent = self.encode_language(language) if language_latent is None else language_latent
        return frames[:, -1].float().mean(dim=(1, 2, 3, 4)) / 255.0 + latent @ self.lang


def make_world_model(**kw) -> FlipWorldModel:
    return FlipWorldModel(
        StandInAction(SHAPES["horizon"]), StandInDynamics(), StandInValue(SHAPES["embedding_dim"]), **kw
    )


def make_env(start: TensorDict | None = None, batch_size=None, **kw) -> FlipWorldModelEnv:
    return FlipWorldModelEnv(make_world_model(**kw), **SHAPES, start=start, batch_size=batch_size)


def make_start(batch: int = 1, seed: int = 0) -> TensorDict:
    """A start observation: mid-grey history frames, a 2×2 grid, a language embedding per row."""
    g = torch.Generator().manual_seed(seed)
    s, v = SHAPES["image_size"], SHAPES["views"]
    history = torch.randint(90, 110, (batch, SHAPES["history"], v, 3, s, s), generator=g).to(torch.uint8)
    query = grid_points(2, s, s)[None, None].expand(batch, v, -1, -1).clone()
    lang = torch.randn(batch, SHAPES["embedding_dim"], generator=g)
    return TensorDict(
        {HISTORY_PIXELS: history, ("query", "points"): query, LANGUAGE_EMBEDDING: lang}, batch_size=[batch]
    )
