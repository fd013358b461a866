"""LIBERO as a TorchRL env with flip_rl's schema: upright multi-view pixels, proprio, replayable sim state.

    env = make_libero_env("libero_10", 0, image_size=64, views=("agentview", "robot0_eye_in_hand"))
    td = env.reset()                       # settled at LIBERO's fixed init state (cycled, or init_state_id)
    td["obs", "pixels"]                    # V×3×H×W uint8, upright (rows flipped from MuJoCo's buffer)
    td["obs", "proprio"]                   # 15 float32 (see flip_rl.envs.observations); with
                                           # object_state=True followed by LIBERO's object-state vector
                                           # (per object: pos, quat, pos and quat relative to the hand)
    td["obs", "sim_state"]                 # S float64, env.raw_env.sim.get_state().flatten()
    td["obs", "fixture_pose"]              # K×7 float64, the jointless bodies' poses (not in sim_state)
    td["language_instruction"], td["success"], td["init_state_id"]

A reset at one of LIBERO's fixed init states first seeds NumPy's global generator by ``(seed, init-state
id)`` (``seed``: the last :meth:`set_seed`'s, 0 by default), because LIBERO drops the jointless fixtures
(task 5's desk caddy) at a random place at every reset and the init state does not hold them: the same id
gives the same scene whatever episodes ran before it, in any worker. A random placement (id >= 1,000,000)
is seeded by its id alone.

``render="on_request"`` renders the cameras of a step only when its input asks (``"render"``, 1 bool, declared
in the state spec, absent = render; resets always render); ``("obs","rendered")`` (1 bool) says whether
``("obs","pixels")`` holds that state's frames (False: zeros). An acting agent that reads pixels only at its
planning steps writes the request (:class:`flip_rl.agents.agent.ActingAgent`); the default ``"every_step"``
renders every step, as before.

``views=()`` builds no offscreen renderer (physics only, ~16 ms/step): scripted experts run this way and
frames are re-rendered later from ``("obs","sim_state")`` with :class:`flip_rl.envs.replay.StateRenderer`,
after it took the episode's ``("obs","fixture_pose")`` (:mod:`flip_rl.envs.fixtures`).
With ``expert=`` (a :class:`~flip_rl.envs.experts.base.ScriptedExpert`) the env also emits the
expert's next action as ``"expert_action"``, so any TorchRL policy (or collector, in any process) can
follow it; ``expert_idle_steps`` truncates an episode that many steps after the expert's plan ended.
With ``expert_noise`` (a standard deviation per action dimension, or one for the six arm dimensions) it
also emits ``"expert_executed_action"``: the expert's action plus temporally correlated Gaussian noise
(AR(1) with ``expert_noise_correlation`` per step, drawn from a generator seeded by the init state), for
demos that show the expert correcting its own deviations while labelled with its clean actions.
A privileged policy can also read ``env.raw_env`` (LIBERO's ``ControlEnv``; ``env.raw_env.env`` is
robosuite's env, whose ``sim`` every reset rebuilds) and ``env.last_raw_obs`` (LIBERO's observation dict
of the last step).
Built on TorchRL's :class:`~torchrl.envs.LiberoWrapper` (init-state selection, termination on success).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs.libs.libero import LiberoWrapper

from flip_rl.envs.fixtures import POSE_DIM, fixture_body_ids, fixture_poses, set_fixture_poses
from flip_rl.envs.libero_tasks import LiberoTask, get_task, init_states
from flip_rl.envs.observations import proprio_from_raw_obs
from flip_rl.envs.raw_env import make_raw_env
from flip_rl.envs.rendering import render_context_for_this_thread, set_antialias, upright
from flip_rl.errors import InputError

DEFAULT_VIEWS = ("agentview", "robot0_eye_in_hand")


def _noise_scale(noise: float | Sequence[float]) -> np.ndarray:
    """``expert_noise`` → per-dimension standard deviations (7,); one number covers the arm, not the gripper."""
    values = np.atleast_1d(np.asarray(noise, dtype=np.float64))
    if values.size == 0:
        return np.zeros(ACTION_DIM)
    if values.size == 1:
        values = np.array([*([float(values[0])] * (ACTION_DIM - 1)), 0.0])
    if values.shape != (ACTION_DIM,) or not np.isfinite(values).all() or (values < 0).any():
        raise InputError(
            f"expert_noise={noise!r}; expected one standard deviation >= 0 or {ACTION_DIM} of them"
        )
    return values


# this env's keys (the schema in flip_rl.data.schema names the same ones; envs sit below data)
EXPERT_ACTION = "expert_action"
EXPERT_EXECUTED_ACTION = "expert_executed_action"
RENDER = "render"  # input, 1 bool: render the cameras at the state this step reaches (render="on_request")
RENDERED = ("obs", "rendered")  # 1 bool: ("obs","pixels") holds this state's frames (False: zeros)
RENDER_MODES = ("every_step", "on_request")
# init-state ids from here on are random placements: LIBERO's placement sampler seeded by the id
RANDOM_PLACEMENT_BASE = 1_000_000
# init-state ids from here on are registered start states (FlipLiberoEnv.register_start_state): any saved
# MuJoCo state with its fixtures' poses, e.g. a state a policy reached, for an expert to continue from
START_STATE_BASE = 2_000_000
ACTION_DIM = 7  # LIBERO's OSC_POSE action: 3 position, 3 rotation deltas and the gripper command


class FlipLiberoEnv(LiberoWrapper):
    """TorchRL's ``LiberoWrapper`` with flip_rl's observation keys (module docstring).

    Differences from TorchRL's: images of any number of views (or none), flipped by rows only (TorchRL's
    ``flip_image`` rotates by 180°, which also mirrors columns), the flattened MuJoCo state per step,
    anti-aliasing control re-applied after every reset (LIBERO's reset rebuilds the simulator and its
    render context), no rendering during the settle steps, and frames rendered after ``mj_forward`` so
    that they are exactly the frames of the recorded state (robosuite renders right after ``mj_step``,
    i.e. with the previous substep's kinematics, so replaying its states would not reproduce them).
    Low-dimensional observations are computed at that same refreshed state.
    """

    def __init__(
        self,
        env: Any,
        *,
        task: LiberoTask | None = None,
        views: Sequence[str] = DEFAULT_VIEWS,
        image_size: int = 64,
        antialias: bool = False,
        expert: Any | None = None,
        expert_idle_steps: int | None = None,
        expert_noise: float | Sequence[float] = 0.0,
        expert_noise_correlation: float = 0.9,
        object_state: bool = False,
        render: str = "every_step",
        **kwargs: Any,
    ):
        if render not in RENDER_MODES:
            raise InputError(f"render={render!r}; expected one of {', '.join(RENDER_MODES)}")
        self.render_when = render
        self._render_next = True  # what _observe renders: set per step from the input's RENDER
        self.object_state = bool(object_state)
        self.expert = expert
        self.expert_idle_steps = expert_idle_steps
        self.expert_noise = _noise_scale(expert_noise)
        if not 0.0 <= float(expert_noise_correlation) < 1.0:
            raise InputError(
                f"expert_noise_correlation={expert_noise_correlation!r}; expected 0 <= value < 1"
            )
        self.expert_noise_correlation = float(expert_noise_correlation)
        self._noise_state = np.zeros(ACTION_DIM)
        self._noise_rng = np.random.default_rng(0)
        self._expert_idle = 0
        self.views = tuple(views)
        self._image_size = int(image_size)
        self.antialias = bool(antialias)
        self.task = task
        self.last_raw_obs: dict[str, np.ndarray] | None = None
        self.current_init_state_id: int | None = None
        self.init_state_sequence: list[int] | None = None  # episode k starts at sequence[k % len]
        self._start_states: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        self._start_fixture_pose: np.ndarray | None = None
        kwargs.setdefault("flip_image", False)
        super().__init__(env, camera=self.views[0] if self.views else "agentview", **kwargs)

    _expert_ready = False  # the expert acts only after a reset handed it the env

    # -- access for privileged policies -------------------------------------------------------------

    @property
    def raw_env(self) -> Any:
        """LIBERO's ``ControlEnv`` (``.env`` is the robosuite env, ``.sim`` its current ``MjSim``)."""
        return self._env

    @property
    def sim(self) -> Any:
        return self._env.sim

    # -- specs and observations ---------------------------------------------------------------------

    def _make_specs(self, env: Any) -> None:
        low, high = env.env.action_spec
        self._action_dim = len(low)
        obs = self._raw_reset(env)
        state_dim = int(env.sim.get_state().flatten().shape[0])
        observation = Composite(
            proprio=Unbounded(shape=self._proprio(obs).shape, dtype=torch.float32, device=self.device),
            sim_state=Unbounded(shape=(state_dim,), dtype=torch.float64, device=self.device),
            fixture_pose=Unbounded(
                shape=(len(fixture_body_ids(env.sim.model)), POSE_DIM),
                dtype=torch.float64,
                device=self.device,
            ),
            shape=(),
        )
        if self.views:
            pixels = self._read_pixels(obs)
            observation["pixels"] = Unbounded(shape=pixels.shape, dtype=torch.uint8, device=self.device)
            if self.on_request:
                observation["rendered"] = Categorical(2, dtype=torch.bool, shape=(1,), device=self.device)
        self.observation_spec = Composite(
            obs=observation,
            language_instruction=NonTensor(shape=(), example_data=self.instruction, device=self.device),
            success=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            init_state_id=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
            shape=(),
        )
        if self.expert is not None:
            self.observation_spec[EXPERT_ACTION] = Bounded(
                low=torch.as_tensor(low, dtype=torch.float32),
                high=torch.as_tensor(high, dtype=torch.float32),
                shape=(self._action_dim,),
                dtype=torch.float32,
                device=self.device,
            )
            if self.expert_noise.any():
                self.observation_spec[EXPERT_EXECUTED_ACTION] = self.observation_spec[EXPERT_ACTION].clone()
        if self.group_repeats is not None:
            self.observation_spec["group_id"] = Unbounded(shape=(1,), dtype=torch.int64, device=self.device)
        self.action_spec = Bounded(
            low=torch.as_tensor(low, dtype=torch.float32),
            high=torch.as_tensor(high, dtype=torch.float32),
            shape=(self._action_dim,),
            dtype=torch.float32,
            device=self.device,
        )
        if self.on_request:
            self.state_spec = Composite(
                {RENDER: Categorical(2, dtype=torch.bool, shape=(1,), device=self.device)}, shape=()
            )
        self.reward_spec = Bounded(low=0.0, high=1.0, shape=(1,), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )

    def _select_init_state(self) -> np.ndarray | None:
        self._placement_seed = None
        self._start_fixture_pose = None
        if self.init_state_sequence:
            index = int(self.init_state_sequence[self._episode_count % len(self.init_state_sequence)])
            self._current_init_state_index = index
            if index in self._start_states:
                state, self._start_fixture_pose = self._start_states[index]
                return state
            if index >= RANDOM_PLACEMENT_BASE:  # LIBERO's own placement sampler, seeded by the id
                self._placement_seed = index
                return None
            self._placement_seed = (self._fixture_seed, index)  # where the fixtures land (module docstring)
            return self.init_states[index]
        state = super()._select_init_state()
        if state is not None:
            self._placement_seed = (self._fixture_seed, self._current_init_state_index)
        return state

    _fixture_seed = 0  # set_seed's: with the init-state id, NumPy's seed at a fixed init state's reset

    def _set_seed(self, seed: int | None) -> None:
        super()._set_seed(seed)
        if seed is not None:
            self._fixture_seed = int(seed) % 2**32

    @property
    def on_request(self) -> bool:
        """Cameras render only at the steps whose input asks (``render="on_request"``, module docstring)."""
        return self.render_when == "on_request" and bool(self.views)

    def _read_pixels(self, obs: dict) -> torch.Tensor:
        from robosuite import macros

        frames = []
        for view in self.views:
            image = obs.get(f"{view}_image")
            if image is None:  # not rendered at this step (render="on_request")
                size = self._image_size
                frames.append(torch.zeros(3, size, size, dtype=torch.uint8))
                continue
            if macros.IMAGE_CONVENTION == "opengl":
                image = upright(image)
            frames.append(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1))
        return torch.stack(frames)

    def _proprio(self, obs: dict) -> np.ndarray:
        """The 15-D proprio vector, followed by LIBERO's ``object-state`` vector if ``object_state``."""
        proprio = proprio_from_raw_obs(obs)
        if not self.object_state:
            return proprio
        if "object-state" not in obs:
            raise InputError(
                f"env.object_state=true: {getattr(self.task, 'name', 'this task')} has no 'object-state' observation"
            )
        return np.concatenate([proprio, np.asarray(obs["object-state"], dtype=np.float32).reshape(-1)])

    def _read_obs(self, obs: dict, *, success: bool) -> TensorDict:
        self.last_raw_obs = obs
        out = TensorDict(
            {
                "obs": {
                    "proprio": torch.from_numpy(self._proprio(obs)),
                    "sim_state": torch.from_numpy(self._env.sim.get_state().flatten().astype(np.float64)),
                    "fixture_pose": torch.from_numpy(fixture_poses(self._env.sim.model)),
                },
                "success": torch.tensor([success], dtype=torch.bool),
                "init_state_id": torch.tensor(
                    [-1 if self.current_init_state_id is None else self.current_init_state_id]
                ),
            },
            batch_size=[],
            device=self.device,
        )
        if self.views:
            out["obs", "pixels"] = self._read_pixels(obs)
        if self.on_request:
            out["obs", "rendered"] = torch.tensor([self._render_next], dtype=torch.bool)
        if self.expert is not None and self._expert_ready:
            action = np.asarray(self.expert.act(obs), dtype=np.float64).reshape(-1)
            if self.expert.finished:
                self._expert_idle += 1
            action = np.clip(action, -1.0, 1.0)
            out[EXPERT_ACTION] = torch.as_tensor(action, dtype=torch.float32)
            if self.expert_noise.any():
                rho = self.expert_noise_correlation
                step = self._noise_rng.standard_normal(ACTION_DIM) * self.expert_noise
                self._noise_state = rho * self._noise_state + np.sqrt(1.0 - rho**2) * step
                executed = np.clip(action + self._noise_state, -1.0, 1.0)
                out[EXPERT_EXECUTED_ACTION] = torch.as_tensor(executed, dtype=torch.float32)
        out.set_non_tensor("language_instruction", self.instruction)
        if self.group_repeats is not None:
            out["group_id"] = torch.tensor([self._current_group], dtype=torch.int64)
        return out

    # -- observing, reset, step ---------------------------------------------------------------------

    def _disable_robosuite_cameras(self, env: Any) -> None:
        # we render the cameras ourselves in _observe(): robosuite renders right after mj_step, with
        # kinematics of the previous physics substep, so its frames would not match the recorded state
        for view in self.views:
            observable = env.env._observables.get(f"{view}_image")
            if observable is not None:
                observable.set_enabled(False)

    def _observe(self, env: Any) -> dict:
        """LIBERO's observation dict at the current state, kinematics refreshed, cameras rendered here."""
        from robosuite import macros

        env.sim.forward()
        obs = dict(env.env._get_observations(force_update=True))
        if self.views and self._render_next:
            render_context_for_this_thread(env.sim)  # this scene's context, current in this thread
            set_antialias(env.sim, self.antialias)  # no-op unless the context was rebuilt
            size = self._image_size
            for view in self.views:
                raw = env.sim.render(camera_name=view, width=size, height=size, depth=False)
                obs[f"{view}_image"] = raw if macros.IMAGE_CONVENTION == "opengl" else raw[::-1]
        return obs

    def _raw_reset(self, env: Any, init_state: np.ndarray | None = None) -> dict:
        """LIBERO reset (rebuilds the sim) → anti-aliasing → init state → settle steps without rendering."""
        self._disable_robosuite_cameras(env)
        seed = getattr(self, "_placement_seed", None)
        if seed is not None:  # robosuite's placement samplers draw from NumPy's global generator
            np.random.seed(seed % 2**32 if isinstance(seed, int) else [int(v) for v in seed])
        env.reset()
        pose = getattr(self, "_start_fixture_pose", None)
        if pose is not None:  # a registered start state: its jointless bodies where its episode had them
            set_fixture_poses(env.sim.model, pose)
        if init_state is not None:
            env.set_init_state(init_state)
        for _ in range(self.settle_steps):
            env.step(self._dummy_action)
        return self._observe(env)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        self._render_next = True  # an episode's first frame is always rendered
        init_state = self._select_init_state()
        self.current_init_state_id = self._current_init_state_index
        obs = self._raw_reset(self._env, init_state)
        self._elapsed = 0
        if self.expert is not None:
            self.expert.reset(self._env)
            self._expert_idle = 0
            self._expert_ready = True
            # the noise of an episode depends on its init state only (whichever worker runs it)
            self._noise_rng = np.random.default_rng([(self._current_init_state_index or 0) + 1, 7])
            self._noise_state = np.zeros(ACTION_DIM)
        if self.group_repeats is not None:
            if self.group_id_mode == "init_state":
                group = self._current_init_state_index
            else:
                group = self._episode_count // self.group_repeats
            self._current_group = self.group_id_offset + group
        out = self._read_obs(obs, success=bool(self._env.check_success()))
        self._episode_count += 1
        out.update(self.full_done_spec.zero())
        if self.on_request:
            out[RENDER] = torch.ones(1, dtype=torch.bool)  # the state spec's entry: render (the default)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        request = tensordict.get(RENDER, None) if self.on_request else None
        self._render_next = True if request is None else bool(request.reshape(-1)[0])
        self._env.step(action)
        self._elapsed += 1
        obs = self._observe(self._env)
        success = bool(self._env.check_success())
        truncated = self.max_episode_steps is not None and self._elapsed >= self.max_episode_steps
        if self.expert_idle_steps is not None and not success:
            truncated = truncated or self._expert_idle > self.expert_idle_steps
        out = self._read_obs(obs, success=success)
        out["reward"] = torch.tensor([float(success)])
        out["terminated"] = torch.tensor([success], dtype=torch.bool)
        out["truncated"] = torch.tensor([truncated and not success], dtype=torch.bool)
        out["done"] = torch.tensor([success or truncated], dtype=torch.bool)
        return out

    def set_init_state_id(self, index: int) -> None:
        """Use LIBERO's fixed init state ``index`` for the following resets (``init_state_mode="fixed"``)."""
        if not 0 <= int(index) < len(self.init_states):
            raise InputError(f"init state id {index} out of range (this task has {len(self.init_states)})")
        self.init_state_sequence = None
        self.init_state_mode = "fixed"
        self.init_state_id = int(index)

    def register_start_state(
        self, index: int, state: np.ndarray, fixture_pose: np.ndarray | None = None
    ) -> None:
        """Make ``index`` (>= ``START_STATE_BASE``) an init state: the flattened MuJoCo ``state`` (S, as
        ``("obs","sim_state")``) with the jointless bodies at ``fixture_pose`` (K×7, ``("obs","fixture_pose")``;
        None: where the reset puts them). Start it with :meth:`set_init_state_sequence`; the settle steps
        still run after it is loaded."""
        index = int(index)
        if index < START_STATE_BASE:
            raise InputError(
                f"start state id {index}: expected an id >= START_STATE_BASE ({START_STATE_BASE})"
            )
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        dim = int(self._env.sim.get_state().flatten().shape[0])
        if state.shape != (dim,):
            raise InputError(
                f"start state {index}: expected a flattened MuJoCo state of {dim} values, got {state.shape}"
            )
        if fixture_pose is not None:
            fixture_pose = np.asarray(fixture_pose, dtype=np.float64)
            want = (len(fixture_body_ids(self._env.sim.model)), POSE_DIM)
            if fixture_pose.shape != want:
                raise InputError(
                    f"start state {index}: fixture_pose expected shape {want}, got {fixture_pose.shape}"
                )
        self._start_states[index] = (state, fixture_pose)

    def set_init_state_sequence(self, indices: Sequence[int]) -> None:
        """Start the next episodes at init states ``indices[0], indices[1], …`` (cycling): LIBERO's fixed
        init states (0 .. n-1), or ids from ``RANDOM_PLACEMENT_BASE`` on, each a fresh placement of the
        task's objects by LIBERO's own sampler under that seed (the same id gives the same placement)."""
        indices = [int(i) for i in indices]
        n = len(self.init_states)
        bad = [
            i
            for i in indices
            if not (0 <= i < n or RANDOM_PLACEMENT_BASE <= i < START_STATE_BASE or i in self._start_states)
        ]
        if not indices or bad:
            raise InputError(
                f"init state ids {bad or indices} invalid (this task has {n} fixed init states, 0-{n - 1}; "
                f"random placements are ids {RANDOM_PLACEMENT_BASE}-{START_STATE_BASE - 1}; start states are "
                f"ids registered with register_start_state)"
            )
        self.init_state_sequence = indices
        self._episode_count = 0

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            self._env.close()
        except Exception:  # noqa: BLE001 - GL teardown errors at close are harmless
            pass
        self.is_closed = True


def make_libero_env(
    suite: str = "libero_10",
    task_id: int = 0,
    image_size: int = 64,
    views: Sequence[str] = DEFAULT_VIEWS,
    init_state_id: int | None = None,
    settle_steps: int = 20,
    max_episode_steps: int = 600,
    antialias: bool = False,
    device: str | torch.device = "cpu",
    *,
    render: str = "every_step",
    init_state_mode: Literal["cycle", "fixed", "random"] | None = None,
    env_kwargs: dict | None = None,
    **kwargs: Any,
) -> FlipLiberoEnv:
    """A LIBERO task as a TorchRL env (module docstring for the keys).

    Resets start at LIBERO's fixed init states: ``init_state_id`` (fixed) if given, else cycling through
    them from 0 (``init_state_mode`` overrides). ``settle_steps`` no-op steps follow (never recorded:
    after ``set_init_state`` free objects start slightly inside the table on mujoco 3.x). Episodes end
    at the first successful step (terminated) or after ``max_episode_steps`` (truncated).
    ``render``: ``"every_step"``, or ``"on_request"`` (cameras rendered only at the steps whose input's
    ``"render"`` is True; module docstring).
    Extra ``kwargs`` go to TorchRL's ``LiberoWrapper`` (e.g. ``group_repeats``).
    """
    if int(image_size) <= 0:
        raise InputError(f"image_size must be a positive int, got {image_size!r}")
    if int(settle_steps) < 0:
        raise InputError(f"settle_steps must be >= 0, got {settle_steps!r}")
    task = get_task(suite, int(task_id))
    views = tuple(views)
    raw = make_raw_env(
        task.bddl_file,
        image_size=image_size,
        views=views,
        antialias=antialias,
        horizon=int(max_episode_steps) + int(settle_steps) + 100,
        **(env_kwargs or {}),
    )
    states = init_states(suite, int(task_id))
    if init_state_mode is None:
        init_state_mode = "fixed" if init_state_id is not None else "cycle"
    if init_state_id is not None and not 0 <= int(init_state_id) < len(states):
        raise InputError(
            f"init_state_id {init_state_id} out of range ({task.name} has {len(states)} init states)"
        )
    env = FlipLiberoEnv(
        raw,
        task=task,
        views=views,
        image_size=int(image_size),
        antialias=antialias,
        instruction=task.language,
        init_states=states,
        init_state_mode=init_state_mode,
        init_state_id=int(init_state_id or 0),
        max_episode_steps=int(max_episode_steps),
        settle_steps=int(settle_steps),
        device=device,
        render=render,
        **kwargs,
    )
    env.task_suite, env.task_id = suite, int(task_id)
    return env
