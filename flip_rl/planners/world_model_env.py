"""FLIP's world model as a TorchRL environment (:class:`~torchrl.envs.model_based.ModelBasedEnvBase`).

Observation (per env row):
    ("history", "pixels")  h×V×3×H×W uint8   the last h frames (real at reset, then imagined)
    ("clip", "pixels")     L×V×3×H×W uint8   the clip the last step generated (at reset: the last frame ×L)
    ("query", "points")    V×K×2 float32      query points (the grid) the flows start from, pixels
    "language_embedding"   E float32
Action: a flow V×L×K×2 float32 (pixels, ``flow[:, 0]`` at the query points).
Step: the dynamics module generates the next L frames from the history and the flow; they are appended
to the history (its last h frames kept). Reward: the value module on the new clip (undiscounted; the
planner discounts). ``done`` is never set: an imagined episode ends when the caller stops.

Randomness: an optional ``("planner", "seed")`` int64 entry in the input (one seed per row) seeds the
dynamics module row by row; without it the env's own generator (``set_seed``) is used.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING, grid_points
from flip_rl.errors import InputError
from flip_rl.planners.world_model import FlipWorldModel, generators_from_seeds

CLIP_PIXELS = ("clip", "pixels")
CLIP_LATENTS = ("clip", "latents")
QUERY_POINTS = ("query", "points")
SEED = ("planner", "seed")
REWARD = "reward"


class FlipWorldModelEnv(ModelBasedEnvBase):
    """Imagined rollouts of FLIP's world model (layout in the module docstring). Batch-unlocked.

    Args:
        world_model: the bundled modules.
        history: h, frames of image history.
        views: V. image_size: H = W. horizon: L, frames per step (= flow length). num_points: K per view.
        embedding_dim: E of the language embedding.
        action_key: where policies write the flow (TorchRL's default ``"action"``).
        seed: seed of the env's own generator (used when the input carries no ``("planner", "seed")``).
    """

    def __init__(
        self,
        world_model: FlipWorldModel,
        *,
        history: int,
        views: int,
        image_size: int,
        horizon: int,
        num_points: int,
        embedding_dim: int,
        action_key: NestedKey = "action",
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        for name, val in (
            ("history", history),
            ("views", views),
            ("image_size", image_size),
            ("horizon", horizon),
            ("num_points", num_points),
            ("embedding_dim", embedding_dim),
        ):
            if int(val) < 1:
                raise InputError(f"FlipWorldModelEnv: {name}={val}; expected >= 1")
        super().__init__(world_model, device=device)
        self.history, self.views, self.image_size = history, views, image_size
        self.horizon, self.num_points, self.embedding_dim = horizon, num_points, embedding_dim
        self._action_key = action_key
        s = image_size
        self.observation_spec = Composite(
            {
                HISTORY_PIXELS: Bounded(0, 255, (history, views, 3, s, s), dtype=torch.uint8),
                CLIP_PIXELS: Bounded(0, 255, (horizon, views, 3, s, s), dtype=torch.uint8),
                QUERY_POINTS: Bounded(0.0, float(s), (views, num_points, 2), dtype=torch.float32),
                LANGUAGE_EMBEDDING: Unbounded((embedding_dim,), dtype=torch.float32),
            },
            shape=(),
        )
        self.action_spec = Composite(
            {action_key: Unbounded((views, horizon, num_points, 2), dtype=torch.float32)}, shape=()
        )
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        self._generator = torch.Generator(device=self.device).manual_seed(seed)

    @property
    def flow_key(self) -> NestedKey:
        return self._action_key

    def default_query(self, grid: int | None = None) -> torch.Tensor:
        """The uniform grid V×K×2 (K = grid², pixels) the flows start from."""
        grid = grid if grid is not None else round(self.num_points**0.5)
        if grid * grid != self.num_points:
            raise InputError(f"num_points={self.num_points} is not a square grid; pass query points")
        pts = grid_points(grid, self.image_size, self.image_size)
        return pts[None].expand(self.views, -1, -1).clone()

    # -- TorchRL hooks ----------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        obs = self.observation_spec.rand(batch).to(self.device)
        if tensordict is not None:
            for key in (HISTORY_PIXELS, QUERY_POINTS, LANGUAGE_EMBEDDING):
                val = tensordict.get(key, None)
                if val is not None:
                    obs.set(key, val.to(self.device).clone())
        if tensordict is None or tensordict.get(QUERY_POINTS, None) is None:
            try:
                obs.set(QUERY_POINTS, self.default_query().expand(*batch, -1, -1, -1).clone())
            except InputError:
                pass
        self._check_obs(obs)
        last = obs.get(HISTORY_PIXELS)[..., -1:, :, :, :, :]
        obs.set(CLIP_PIXELS, last.expand(*batch, self.horizon, *last.shape[-4:]).clone())
        return obs

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1)
        flows = flat.get(self._action_key)[:, None]
        seeds = flat.get(SEED, None)
        generator = (
            generators_from_seeds(seeds, self.device) if seeds is not None else self._shared_generator(flows)
        )
        out = self.step_candidates(flat, flows, generator)
        return out.squeeze(1).reshape(batch)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))

    # -- batched candidates (used by the planner) ---------------------------------------------------------
    def step_candidates(
        self,
        tensordict: TensorDictBase,
        flows: torch.Tensor,
        generator: torch.Generator | list[torch.Generator] | None = None,
        score: bool = True,
        lazy: bool = False,
    ) -> TensorDict:
        """Step each of R rows with each of its A candidate flows, in ONE call per module.

        Args:
            tensordict: R rows of observations (history, language, query).
            flows: R×A×V×L×K×2 candidate flows.
            generator: ``None``, one generator, or R·A generators (row-major) for the dynamics module.
            score: call the value module; ``False`` (FLIP-NV) leaves the reward NaN.
            lazy: keep the clips as latents (``("clip", "latents")``), decoding only the frames the value
                reads; :meth:`complete_candidates` decodes the kept ones (needs a latent dynamics module).

        Returns:
            the next observations and rewards, a TensorDict of batch R×A (``"reward"`` R×A×1).
        """
        rows, cands = flows.shape[:2]
        if tensordict.batch_size != torch.Size([rows]):
            raise InputError(
                f"step_candidates: tensordict batch {tuple(tensordict.batch_size)}; expected ({rows},)"
            )
        expected = (self.views, self.horizon, self.num_points, 2)
        if tuple(flows.shape[2:]) != expected:
            raise InputError(
                f"flows of shape {tuple(flows.shape)}; expected (R, A, {', '.join(map(str, expected))})"
            )
        history = tensordict.get(HISTORY_PIXELS)
        language = tensordict.get(LANGUAGE_EMBEDDING)
        index = torch.arange(rows, device=flows.device).repeat_interleave(cands)
        wm: FlipWorldModel = self.world_model
        flat_flows = flows.reshape(rows * cands, *expected)
        lazy = lazy and wm.has_latents
        nan = torch.full((rows * cands,), float("nan"), device=flows.device)
        entries = {
            QUERY_POINTS: tensordict.get(QUERY_POINTS)[index],
            LANGUAGE_EMBEDDING: language[index],
            "done": torch.zeros(rows * cands, 1, dtype=torch.bool, device=flows.device),
            "terminated": torch.zeros(rows * cands, 1, dtype=torch.bool, device=flows.device),
        }
        if lazy:
            latents = wm.imagine_latents(history, flat_flows, language, generator, index)
            reward = wm.score_latents(latents, language, index) if score else nan
            entries.update({CLIP_LATENTS: latents, HISTORY_PIXELS: history[index]})
        else:
            clip = wm.imagine(history, flat_flows, language, generator, index)
            reward = wm.score(clip, language, index) if score else nan
            new_history = torch.cat([history[index], clip], dim=1)[:, -self.history :]
            entries.update({CLIP_PIXELS: clip, HISTORY_PIXELS: new_history})
        entries[REWARD] = reward[:, None]
        out = TensorDict(entries, batch_size=[rows * cands], device=self.device)
        return out.reshape(rows, cands)

    def complete_candidates(self, chosen: TensorDictBase) -> TensorDictBase:
        """Decode the clips of lazily stepped candidates (any batch) and append them to their history."""
        latents = chosen.get(CLIP_LATENTS, None)
        if latents is None:
            return chosen
        batch = chosen.batch_size
        flat = chosen.reshape(-1)
        clip = self.world_model.decode(flat.get(CLIP_LATENTS))
        history = torch.cat([flat.get(HISTORY_PIXELS), clip], dim=1)[:, -self.history :]
        flat = flat.exclude(CLIP_LATENTS).set(CLIP_PIXELS, clip).set(HISTORY_PIXELS, history)
        return flat.reshape(batch)

    def _shared_generator(self, flows: torch.Tensor) -> list[torch.Generator]:
        seeds = torch.randint(0, 2**62, (flows.shape[0] * flows.shape[1],), generator=self._generator)
        return generators_from_seeds(seeds, self.device)

    def _check_obs(self, obs: TensorDictBase) -> None:
        for key in (HISTORY_PIXELS, QUERY_POINTS, LANGUAGE_EMBEDDING):
            want = self.observation_spec[key].shape
            got = obs.get(key).shape[obs.batch_dims :]
            if got != want:
                raise InputError(f"reset input {key}: shape {tuple(got)} per row; expected {tuple(want)}")
        if obs.get(HISTORY_PIXELS).dtype != torch.uint8:
            raise InputError(
                f"reset input {HISTORY_PIXELS}: dtype {obs.get(HISTORY_PIXELS).dtype}; expected uint8"
            )
