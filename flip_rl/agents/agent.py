"""The acting agent: ``TensorDictSequential(planner, policy)`` run with a receding horizon in a real env.

Every ``n_action_steps`` env steps (and at every episode start) the agent builds the model input from
its own observation history — ``("history","pixels")`` h×V×3×H×W uint8 (padded with the first frame
at an episode start, as the clip store pads), ``("history","proprio")`` h×P, the language embedding
and the query grid ``("query","points")`` V×K×2 — runs the planner (writes ``("plan","flow")`` and
``("plan","video")``) and the plan-conditioned policy (writes a chunk of Ta actions), and then executes
the chunk's first ``n_action_steps`` actions, one per env step. The ``dp`` variant needs no plan: its
agent is the policy alone.

The env's TensorDict needs ``("obs","pixels")`` V×3×H×W uint8, ``("obs","proprio")`` P and
``"language_instruction"``; episode starts are read from ``"is_init"`` (TorchRL's ``InitTracker``
transform, added by :func:`make_agent_env`) or signalled by :meth:`ActingAgent.reset`.
Batched envs (leading batch dims) are handled row by row: each row keeps its own history and queue.
A ``"_step"`` entry (TorchRL's partial-step mask, one bool per row) leaves the rows it marks False alone:
no history update, no planning, no action taken from their queue (their action is zeros).

Rendering. The agent reads pixels only when it plans, the frames t-h+1 .. t of a planning step t; with its
actions it writes ``"render"`` (1 bool per row): whether the observation the env returns next will be read
(a row with l actions left after this step reads it iff l < h). An env built with ``render="on_request"``
(:func:`flip_rl.envs.libero.make_libero_env`) renders its cameras only then and marks the other steps'
``("obs","pixels")`` as not rendered (``("obs","rendered")`` False); others ignore the request. The same
frames are read either way, so the actions are the same. A plan whose history holds a frame marked not
rendered raises :class:`~flip_rl.errors.InputError`.

Noise. By default the rows that need a chunk at one step are sampled together, from torch's global RNG
(and the planner's own seed sequence). After :meth:`ActingAgent.seed_row` a row is sampled alone, with
its own ``torch.Generator`` and its own planner seed state, so its episode acts exactly as it would in an
unbatched run after ``torch.manual_seed(seed)`` / ``planner.reset_seed(planner_seed)``, whatever runs in
the other rows (the closed-loop evaluator with ``eval.workers > 1``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Composite, Unbounded

from flip_rl.data.schema import (
    ACTION,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE,
    LANGUAGE_EMBEDDING,
    PIXELS,
    PIXELS_RENDERED,
    PROPRIO,
    QUERY_POINTS,
    RENDER,
    grid_points,
)
from flip_rl.errors import InputError
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy

IS_INIT = "is_init"
REPLANNED = ("agent", "replanned")  # 1 bool per row: this step started a new chunk (a plan was made)


class ActingAgent(TensorDictModuleBase):
    """Receding-horizon agent (module docstring): plan, predict Ta actions, execute ``n_action_steps``, replan.

    Args:
        policy: the trained :class:`PlanConditionedDiffusionPolicy` (its ground-truth plan keys are remapped
            to the planner's with :meth:`~PlanConditionedDiffusionPolicy.for_planner`).
        planner: a TensorDict module writing ``("plan","flow")`` / ``("plan","video")`` from history pixels,
            query points and the language embedding (e.g. ``BeamSearchPlanner``); unused for ``dp``.
        n_action_steps: actions executed per chunk (<= the policy's action horizon).
        language_encoder: object with ``encode(list[str]) -> N×E`` for ``"language_instruction"``; or give
        language_embedding: a fixed E (or N×E) embedding instead.
        grid: query grid side (K = grid²); default: the policy's number of points.
        record_plans: keep each plan (flow V×L×K×2, video L×V×3×H×W of the first replanning row, that
            ``"row"``) in ``plan_log`` (for episode videos; cleared by the caller).

    ``plan_hook`` (default None): called as ``plan_hook(model_td, step)`` after each planning call with the
    model TensorDict (history, query points, plan and chunk) and the agent call index; a dict it returns is
    added to that call's ``plan_log`` entry. It runs outside the planning / control timers and must leave
    ``model_td`` and the RNGs alone (e.g. :class:`~flip_rl.evaluation.plan_compare.OracleComparison`).
    """

    def __init__(
        self,
        policy: PlanConditionedDiffusionPolicy,
        planner: TensorDictModuleBase | None = None,
        *,
        n_action_steps: int | None = None,
        language_encoder: Any = None,
        language_embedding: torch.Tensor | None = None,
        grid: int | None = None,
        action_key: Any = ACTION,
        record_plans: bool = False,
    ):
        super().__init__()
        dims = policy.dims
        self.n_action_steps = int(policy.cfg.n_action_steps if n_action_steps is None else n_action_steps)
        if not 1 <= self.n_action_steps <= dims.action_horizon:
            raise InputError(
                f"n_action_steps={self.n_action_steps}; expected 1..{dims.action_horizon} (the action horizon)"
            )
        self.needs_plan = policy.network.use_flow or policy.network.use_video
        if self.needs_plan and planner is None:
            raise InputError(f"policy variant {policy.cfg.variant!r} needs a planner for its plan")
        self.policy = policy.for_planner() if self.needs_plan else policy
        self.planner = planner if self.needs_plan else None
        modules = [self.planner, self.policy] if self.needs_plan else [self.policy]
        self.plan_and_act = TensorDictSequential(*modules)
        if language_encoder is None and language_embedding is None:
            raise InputError("ActingAgent needs a language_encoder or a language_embedding")
        self.language_encoder = language_encoder
        self.fixed_language = (
            None if language_embedding is None else torch.as_tensor(language_embedding).float()
        )
        side = int(round(dims.num_points**0.5)) if grid is None else int(grid)
        if side * side != dims.num_points:
            raise InputError(f"grid={side}: {side}² query points != the policy's {dims.num_points}")
        self.register_buffer(
            "query",
            grid_points(side, dims.image_size, dims.image_size)[None].expand(dims.views, -1, -1).clone(),
        )
        self.action_key = action_key
        self.in_keys = [PIXELS, PROPRIO, LANGUAGE]
        self.out_keys = [action_key, REPLANNED, RENDER]
        # a full output spec lets TorchRL collectors skip their dry-run call (which would plan once)
        self.spec = Composite(
            {
                action_key: Unbounded(shape=(dims.action_dim,)),
                REPLANNED: Unbounded(shape=(1,), dtype=torch.bool),
                RENDER: Unbounded(shape=(1,), dtype=torch.bool),
            }
        )
        self._language_cache: dict[str, torch.Tensor] = {}
        self.record_plans = record_plans
        self.plan_log: list[dict[str, Any]] = []
        self.plan_hook: Callable[[TensorDictBase, int], dict[str, Any] | None] | None = None
        self.reset()
        self._row_noise: dict[int, dict[str, Any]] = {}  # row → its generator, planner seed state, seconds

    # -- state ---------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every row's history and action queue (the next call starts new episodes)."""
        self._hist_pix: torch.Tensor | None = None
        self._hist_prop: torch.Tensor | None = None
        self._hist_rendered: torch.Tensor | None = None  # n×h bool: the history frame was rendered
        self._queue: torch.Tensor | None = None
        self._left: torch.Tensor | None = None  # actions left in each row's queue
        self.plan_calls = 0  # calls of plan_and_act (every row needing a chunk, or one seeded row)
        self.plan_steps: list[int] = []  # env step (agent call index) of each call
        self.calls = 0
        self.planning_seconds = 0.0
        self.control_seconds = 0.0
        self.last_plan: TensorDict | None = None  # the model td of the last call (plan + chunk), for viz

    def seed_row(self, row: int, seed: int, planner_seed: int | None = None) -> None:
        """Sample row ``row``'s chunks alone from now on (module docstring, "Noise"): the policy's noise from a
        ``torch.Generator`` seeded ``seed``, the planner's from ``planner_seed`` (planners with ``reset_seed``);
        its planning / control seconds restart at 0 (:meth:`row_seconds`)."""
        state: dict[str, Any] = {
            "generator": torch.Generator().manual_seed(int(seed)),
            "planner": None,
            "planning_seconds": 0.0,
            "control_seconds": 0.0,
        }
        if self.planner is not None and hasattr(self.planner, "reset_seed"):
            saved = self._planner_state()
            self.planner.reset_seed(planner_seed)
            state["planner"] = self._planner_state()
            self._set_planner_state(saved)
        self._row_noise[int(row)] = state

    def unseed_rows(self) -> None:
        """Back to sampling every row together from the global RNG (the default)."""
        self._row_noise = {}

    def row_seconds(self, row: int) -> tuple[float, float]:
        """Planning and control seconds of row ``row`` since its :meth:`seed_row`."""
        state = self._row_noise[int(row)]
        return state["planning_seconds"], state["control_seconds"]

    def _planner_state(self) -> tuple[Any, Any]:
        return getattr(self.planner, "seeds", None), getattr(self.planner, "calls", None)

    def _set_planner_state(self, state: tuple[Any, Any]) -> None:
        seeds, calls = state
        if seeds is not None:
            self.planner.seeds = seeds
        if calls is not None:
            self.planner.calls = calls

    def _language(self, flat: TensorDictBase, n: int) -> torch.Tensor:
        if self.fixed_language is not None:
            emb = self.fixed_language
            return emb.expand(n, -1) if emb.dim() == 1 else emb
        if LANGUAGE not in flat.keys():
            raise InputError(f"ActingAgent: the env tensordict has no {LANGUAGE!r} to embed")
        texts = flat[LANGUAGE]  # a str, or a list of str for batched rows
        texts = [texts] if isinstance(texts, str) else [str(t) for t in texts]
        texts = texts * n if len(texts) == 1 else texts
        missing = [t for t in set(texts) if t not in self._language_cache]
        if missing:
            for text, emb in zip(missing, self.language_encoder.encode(missing), strict=True):
                self._language_cache[text] = emb.float()
        return torch.stack([self._language_cache[t] for t in texts])

    def _update_history(
        self,
        pix: torch.Tensor,
        prop: torch.Tensor,
        rendered: torch.Tensor,
        new: torch.Tensor,
        active: torch.Tensor,
    ) -> None:
        h = self.policy.dims.history
        n = pix.shape[0]
        if self._hist_pix is None or self._hist_pix.shape[0] != n:
            self._hist_pix = pix[:, None].repeat_interleave(h, 1).clone()
            self._hist_prop = prop[:, None].repeat_interleave(h, 1).clone()
            self._hist_rendered = rendered[:, None].repeat_interleave(h, 1).clone()
            self._left = torch.zeros(n, dtype=torch.long)
            self._queue = torch.zeros(n, self.n_action_steps, self.policy.dims.action_dim)
            return
        if active.all():
            self._hist_pix = torch.cat([self._hist_pix[:, 1:], pix[:, None]], 1)
            self._hist_prop = torch.cat([self._hist_prop[:, 1:], prop[:, None]], 1)
            self._hist_rendered = torch.cat([self._hist_rendered[:, 1:], rendered[:, None]], 1)
        else:
            self._hist_pix[active] = torch.cat([self._hist_pix[active, 1:], pix[active, None]], 1)
            self._hist_prop[active] = torch.cat([self._hist_prop[active, 1:], prop[active, None]], 1)
            self._hist_rendered[active] = torch.cat(
                [self._hist_rendered[active, 1:], rendered[active, None]], 1
            )
        new = new & active
        if new.any():
            self._hist_pix[new] = pix[new][:, None].repeat_interleave(h, 1)
            self._hist_prop[new] = prop[new][:, None].repeat_interleave(h, 1)
            self._hist_rendered[new] = rendered[new][:, None].repeat_interleave(h, 1)
            self._left[new] = 0

    # -- acting --------------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        pix, prop = flat.get(PIXELS, None), flat.get(PROPRIO, None)
        if pix is None or prop is None:
            raise InputError(f"ActingAgent: the env tensordict needs {PIXELS} and {PROPRIO}")
        dims = self.policy.dims
        if tuple(pix.shape[1:]) != (dims.views, 3, dims.image_size, dims.image_size):
            raise InputError(
                f"{PIXELS}: {tuple(pix.shape[1:])} per row; the policy was trained on "
                f"{(dims.views, 3, dims.image_size, dims.image_size)}"
            )
        n = pix.shape[0]
        init = flat.get(IS_INIT, None)
        new = torch.zeros(n, dtype=torch.bool) if init is None else init.reshape(n).bool().cpu()
        step = flat.get("_step", None)  # TorchRL's partial-step mask
        active = torch.ones(n, dtype=torch.bool) if step is None else step.reshape(n).bool().cpu()
        rendered = flat.get(PIXELS_RENDERED, None)
        rendered = torch.ones(n, dtype=torch.bool) if rendered is None else rendered.reshape(n).bool().cpu()
        self._update_history(pix.cpu(), prop.float().cpu(), rendered, new, active)
        need = (self._left == 0) & active
        if need.any():
            self._plan(flat, need)
        idx = (self.n_action_steps - self._left).clamp(max=self.n_action_steps - 1)
        action = self._queue[torch.arange(n), idx]
        if not active.all():
            action[~active] = 0.0
        self._left[active] -= 1
        self.calls += 1
        # the next observation is read iff the next plan's history reaches back to it (module docstring)
        render = (self._left < self.policy.dims.history) | ~active
        tensordict.set(self.action_key, action.reshape(*batch, -1).to(pix.device))
        tensordict.set(REPLANNED, need.reshape(*batch, 1).to(pix.device))
        tensordict.set(RENDER, render.reshape(*batch, 1).to(pix.device))
        return tensordict

    def _plan(self, flat: TensorDictBase, rows: torch.Tensor) -> None:
        unrendered = rows & ~self._hist_rendered.all(1)
        if unrendered.any():
            raise InputError(
                f"ActingAgent: the plan at call {self.calls} (row(s) {unrendered.nonzero().reshape(-1).tolist()}) "
                f"reads a frame the env did not render ({PIXELS_RENDERED} False): step the env with the "
                f"agent's {RENDER!r} requests"
            )
        language = self._language(flat, flat.shape[0])
        alone = [i for i in rows.nonzero().reshape(-1).tolist() if i in self._row_noise]
        together = rows.clone()
        together[alone] = False
        if together.any():
            self._plan_rows(language, together)
        for i in alone:
            mask = torch.zeros_like(rows)
            mask[i] = True
            state = self._row_noise[i]
            saved = None
            if state["planner"] is not None:
                saved = self._planner_state()
                self._set_planner_state(state["planner"])
            try:
                planning, control = self._plan_rows(language, mask, state["generator"])
            finally:
                if saved is not None:
                    state["planner"] = self._planner_state()
                    self._set_planner_state(saved)
            state["planning_seconds"] += planning
            state["control_seconds"] += control

    def _plan_rows(
        self, language: torch.Tensor, rows: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[float, float]:
        """Plan and sample a chunk for ``rows`` (n bool) in one call; (planning, control) seconds."""
        n = int(rows.sum())
        device = self.query.device
        model_td = TensorDict(
            {
                HISTORY_PIXELS: self._hist_pix[rows].to(device),
                HISTORY_PROPRIO: self._hist_prop[rows].to(device),
                LANGUAGE_EMBEDDING: language[rows].to(device),
                QUERY_POINTS: self.query.expand(n, -1, -1, -1),
            },
            batch_size=[n],
            device=device,
        )
        planning = control = 0.0
        modules = list(self.plan_and_act.module)
        for i, module in enumerate(modules):
            t0 = time.perf_counter()
            if module is self.policy and generator is not None:
                module(model_td, generator=generator)
            else:
                module(model_td)
            elapsed = time.perf_counter() - t0
            if self.needs_plan and i == 0:
                planning += elapsed
            else:
                control += elapsed
        self.planning_seconds += planning
        self.control_seconds += control
        chunk = model_td.get(ACTION)
        self._queue[rows] = chunk[:, : self.n_action_steps].float().cpu()
        self._left[rows] = self.n_action_steps
        self.plan_calls += 1
        self.plan_steps.append(self.calls)
        extra = self.plan_hook(model_td, self.calls) if self.plan_hook is not None else None
        if self.record_plans and self.needs_plan:
            entry = {"step": self.calls, "row": int(rows.nonzero()[0, 0])}
            for name, key in (("flow", self.policy.flow_key), ("video", self.policy.video_key)):
                value = model_td.get(key, None)
                if value is not None:
                    entry[name] = value[0].cpu()
            entry.update(extra or {})
            self.plan_log.append(entry)
        self.last_plan = model_td
        return planning, control
