"""The privileged planner: the plans a perfect world model would give, from the scripted expert's continuation.

At each planning call the planner forks the scripted expert at the real episode's current state and rolls it
out for L steps in a physics-only shadow env of the task; the plan is what the demos' annotation would hold
for that rollout (:mod:`flip_rl.annotate.sim_tracker`, :mod:`flip_rl.data.clips`):

    ("plan", "flow")     V×L×K×2 float32 px   exact tracks of the query grid over states s_T .. s_T+L-1
    ("plan", "video")    L×V×3×H×W uint8      frames of states s_T+1 .. s_T+L
    ("flow", "visible")  V×L×K bool           the tracks' visibility (for policies trained with it)

where s_T is the real env's current state. Steps past the expert's end (or the task's success, where a demo
ends) repeat the last state, as the clip store pads.

Forking. An :class:`OracleRecorder` on the real env records every state of the episode (with the simulator
state that the flattened state lacks: MuJoCo's warm start and controls, the gripper's integrated command, the
arm controller's goal orientation); the real env is only read. A
:class:`~flip_rl.envs.experts.plan_expert.PlanExpert` is a generator that reads the scene live (its phase is
where the generator stands) and cannot be copied, so the expert that continues from s_T is one of:

- ``continuation="restart"`` (default): a fresh expert started in the shadow at s_T. Its skills resume from
  what the scene shows (:mod:`flip_rl.envs.experts.libero_10`): a skill whose goal already holds is skipped,
  an object already in the hand is carried to its placement without a new grasp. It continues from whatever
  state the policy reached, as a demonstrator taking over would.
- ``continuation="lockstep"``: the expert of the episode's first state, fed the recorded states 0 .. T-1
  before the rollout from s_T (~T expert calls per plan, no physics). Its phase follows its own schedule,
  not the policy's progress: where the policy moved otherwise, its plan may retry a grasp the policy made
  or stop (the expert finished) while the task is not done.

    planner = OraclePlanner("libero_10", 5, image_size=32, views=views, horizon=8)
    env = make_agent_env(...)                    # the real env (a FlipLiberoEnv under transforms)
    planner.attach(env.base_env)
    env.append_transform(OracleRecorder(planner))
    planner(td)                                  # td: one row with ("query","points") V×K×2
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.transforms import Transform

from flip_rl.annotate.sim_tracker import record_scene, track_scene
from flip_rl.data.schema import FLOW_VISIBLE, PLAN_FLOW, PLAN_VIDEO, QUERY_POINTS
from flip_rl.envs.experts import make_expert
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.experts.plan_expert import PlanExpert
from flip_rl.envs.fixtures import fixture_poses, set_fixture_poses
from flip_rl.envs.libero import make_libero_env
from flip_rl.envs.rendering import render_context_for_this_thread
from flip_rl.envs.replay import StateRenderer
from flip_rl.errors import InputError

CONTINUATIONS = ("restart", "lockstep")


@dataclass
class SimSnapshot:
    """One step of a real episode: the flattened MuJoCo state S (what the store saves and the renderer reads),
    MuJoCo's whole integration state (``mj_getState(mjSTATE_INTEGRATION)``: also the solver's warm start,
    controls, applied forces, mocap poses), robosuite's gripper command G (its integrated ``current_action``)
    and the arm controller's goal orientation 3×3 (OSC keeps it through steps whose rotation delta is zero);
    none of the last three is in the flattened state."""

    state: np.ndarray
    physics: np.ndarray
    gripper: np.ndarray
    goal_ori: np.ndarray | None


@dataclass
class EpisodeRecord:
    """The real episode so far: its fixture poses (K×7) and one snapshot per step (reset first)."""

    fixture_pose: np.ndarray
    steps: list[SimSnapshot] = field(default_factory=list)


def _mj(sim: Any) -> tuple[Any, Any]:
    """The raw ``mujoco.MjModel`` / ``MjData`` of a robosuite ``MjSim``."""
    return sim.model._model, sim.data._data


def snapshot(raw_env: Any) -> SimSnapshot:
    """The current :class:`SimSnapshot` of a LIBERO ``ControlEnv`` (read only)."""
    robosuite_env = raw_env.env
    sim = robosuite_env.sim
    model, data = _mj(sim)
    physics = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
    return SimSnapshot(
        state=np.asarray(sim.get_state().flatten(), dtype=np.float64).copy(),
        physics=physics,
        gripper=np.array(robosuite_env.robots[0].gripper.current_action, dtype=np.float64),
        goal_ori=_copy(getattr(robosuite_env.robots[0].controller, "goal_ori", None)),
    )


def _copy(value: Any) -> np.ndarray | None:
    return None if value is None else np.array(value, dtype=np.float64)


def load_snapshot(raw_env: Any, snap: SimSnapshot) -> dict[str, np.ndarray]:
    """Put a LIBERO ``ControlEnv`` into ``snap`` and return LIBERO's observation there (as
    :class:`~flip_rl.envs.libero.FlipLiberoEnv` observes: kinematics refreshed, then the observables)."""
    robosuite_env = raw_env.env
    sim = robosuite_env.sim
    model, data = _mj(sim)
    mujoco.mj_setState(model, data, snap.physics, mujoco.mjtState.mjSTATE_INTEGRATION)
    robot = robosuite_env.robots[0]
    robot.gripper.current_action = snap.gripper.copy()
    robot.controller.goal_ori = _copy(snap.goal_ori)
    sim.forward()
    return dict(robosuite_env._get_observations(force_update=True))


@dataclass
class OracleSettings:
    """What an oracle plan depends on (the closed loop's episode-log header reads it as the planner's config)."""

    horizon: int
    image_size: int
    views: list[str]
    depth_tolerance: float
    depth_tolerance_rel: float
    antialias: bool
    continuation: str


class OraclePlanner(TensorDictModuleBase):
    """Privileged planner of one LIBERO task at a time (module docstring): expert rollouts in a shadow env.

    Args:
        suite, task_id: the task (None: the first :meth:`attach`'s; :meth:`attach` switches to the env's).
        image_size: H = W of the rendered plan (the policy's).
        views: the V camera views of the plan (the policy's, in its order).
        horizon: L, frames of the flow / video plan (the policy's ``plan_horizon``).
        depth_tolerance, depth_tolerance_rel: the sim tracker's occlusion test (m), as the store was annotated.
        antialias: render the video plan anti-aliased (as envs with ``env.antialias``); the tracks always
            use exact (aliased) depth.
        expert_factory: ``(suite, task_id) → ScriptedExpert`` (default: :func:`flip_rl.envs.experts.make_expert`).
        continuation: ``"restart"`` or ``"lockstep"``: which expert continues from the current state (module
            docstring, "Forking").
    """

    def __init__(
        self,
        suite: str | None = None,
        task_id: int | None = None,
        *,
        image_size: int,
        views: Sequence[str],
        horizon: int,
        depth_tolerance: float = 0.01,
        depth_tolerance_rel: float = 0.02,
        antialias: bool = False,
        expert_factory: Callable[[str, int], ScriptedExpert] = make_expert,
        continuation: str = "restart",
    ) -> None:
        super().__init__()
        if int(horizon) < 1:
            raise InputError(f"OraclePlanner: horizon={horizon}; expected >= 1")
        if continuation not in CONTINUATIONS:
            raise InputError(
                f"OraclePlanner: continuation={continuation!r}; expected one of {list(CONTINUATIONS)}"
            )
        self.continuation = continuation
        self.image_size, self.views, self.horizon = int(image_size), tuple(views), int(horizon)
        self.depth_tolerance, self.depth_tolerance_rel = float(depth_tolerance), float(depth_tolerance_rel)
        self.antialias = bool(antialias)
        self.expert_factory = expert_factory
        self.in_keys = [QUERY_POINTS]
        self.out_keys = [PLAN_FLOW, PLAN_VIDEO, FLOW_VISIBLE]
        self.config = OracleSettings(
            self.horizon,
            self.image_size,
            list(self.views),
            self.depth_tolerance,
            self.depth_tolerance_rel,
            self.antialias,
            self.continuation,
        )
        self.task: tuple[str, int] | None = None
        self.shadow: Any = None
        self.renderer: Any = None
        self.rgb_renderer: Any = None
        self.env: Any = None
        self.record: EpisodeRecord | None = None
        self.calls = 0
        if suite is not None and task_id is not None:
            self.set_task(suite, int(task_id))

    # -- task and real env ---------------------------------------------------------------------------
    def set_task(self, suite: str, task_id: int) -> None:
        """Build the shadow env and renderers of ``suite``/``task_id`` (no-op if they are already that task's)."""
        if self.task == (suite, int(task_id)):
            return
        self.close()
        self.shadow = make_libero_env(suite, int(task_id), views=())
        kwargs = {"image_size": self.image_size, "views": self.views}
        self.renderer = StateRenderer(suite, int(task_id), depth=True, segmentation=True, **kwargs)
        self.rgb_renderer = (
            StateRenderer(suite, int(task_id), antialias=True, **kwargs) if self.antialias else None
        )
        self.task = (suite, int(task_id))
        self._restore_env_context()

    def attach(self, env: Any) -> None:
        """Plan for the episodes of ``env`` (a :class:`~flip_rl.envs.libero.FlipLiberoEnv`), whose steps an
        :class:`OracleRecorder` records; switches to its task."""
        self.env = env
        self.record = None
        self.set_task(env.task_suite, int(env.task_id))
        self._restore_env_context()

    def _restore_env_context(self) -> None:
        # leave the attached env's GL context current: LIBERO's reset frees the env's old MuJoCo render
        # context in whichever context is current, and freed while one of our renderers' is, it deletes
        # that renderer's buffers (it renders noise from then on)
        if self.env is not None:
            render_context_for_this_thread(self.env.sim)

    def observe(self, new_episode: bool) -> None:
        """Record the attached env's current step (``new_episode``: it was just reset)."""
        if self.env is None:
            raise InputError("OraclePlanner.observe: attach(env) first")
        raw = self.env.raw_env
        if new_episode or self.record is None:
            self.record = EpisodeRecord(fixture_pose=fixture_poses(raw.sim.model).copy())
        self.record.steps.append(snapshot(raw))

    def close(self) -> None:
        """Free the shadow env and the renderers."""
        for name in ("shadow", "renderer", "rgb_renderer"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.close()
            setattr(self, name, None)
        self.task = None

    # -- planning ------------------------------------------------------------------------------------
    def rollout(self, record: EpisodeRecord) -> np.ndarray:
        """The expert's continuation from ``record``'s last step: (L+1)×S flattened states s_T .. s_T+L."""
        if not record.steps:
            raise InputError("OraclePlanner: the episode record is empty (no reset was recorded)")
        raw = self.shadow.raw_env
        set_fixture_poses(raw.sim.model, record.fixture_pose)
        expert = self.expert_factory(*self.task)
        if self.continuation == "restart":
            obs = load_snapshot(raw, record.steps[-1])
            expert.reset(raw)
        else:
            load_snapshot(raw, record.steps[0])
            expert.reset(raw)
            for snap in record.steps[:-1]:  # the lockstep expert's calls at s_0 .. s_T-1
                expert.act(load_snapshot(raw, snap))
            obs = load_snapshot(raw, record.steps[-1])
        states = [record.steps[-1].state]
        stopped = bool(raw.check_success())
        raw.env.timestep, raw.env.done = 0, False  # robosuite's own horizon never ends a rollout
        for _ in range(self.horizon):
            if not stopped:
                action = np.clip(np.asarray(expert.act(obs), dtype=np.float64).reshape(-1), -1.0, 1.0)
                # executed as the env executes a demo's float32 ("expert_action") or the policy's actions
                action = action.astype(np.float32).astype(np.float64)
                stopped = expert.finished
            if stopped:
                states.append(states[-1])
                continue
            raw.step(action)
            raw.env.sim.forward()
            obs = dict(raw.env._get_observations(force_update=True))
            states.append(np.asarray(raw.env.sim.get_state().flatten(), dtype=np.float64).copy())
            stopped = bool(raw.check_success())
        return np.stack(states)

    def plan(self, record: EpisodeRecord, grid_uv: np.ndarray) -> dict[Any, torch.Tensor]:
        """The plan of ``record``'s last step for query points ``grid_uv`` (K×2 px): flow V×L×K×2 float32,
        video L×V×3×H×W uint8, visible V×L×K bool."""
        states = self.rollout(record)
        self.renderer.set_fixture_poses(record.fixture_pose)
        rec = record_scene(self.renderer, states)
        points, visible = track_scene(
            rec,
            grid_uv,
            self.horizon,
            depth_tolerance=self.depth_tolerance,
            depth_tolerance_rel=self.depth_tolerance_rel,
        )
        if self.rgb_renderer is not None:
            self.rgb_renderer.set_fixture_poses(record.fixture_pose)
            rgb = self.rgb_renderer.render_rgb(states[1:])
        else:
            rgb = rec.rgb[1:]
        self._restore_env_context()
        return {
            PLAN_FLOW: torch.from_numpy(points[0]),
            PLAN_VIDEO: torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 1, 4, 2, 3).contiguous(),
            FLOW_VISIBLE: torch.from_numpy(visible[0]),
        }

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan for the one row of ``tensordict`` (its ``("query","points")`` 1×V×K×2) at the real env's state."""
        if self.record is None:
            raise InputError("OraclePlanner: no recorded episode (attach(env) and add an OracleRecorder)")
        if tensordict.batch_size != torch.Size([1]):
            raise InputError(
                f"OraclePlanner plans for one env (batch [1]), got batch {list(tensordict.batch_size)}: "
                "run the oracle-plan evaluation with eval.workers=1"
            )
        query = tensordict.get(QUERY_POINTS)[0].detach().cpu().double()  # V×K×2
        if query.shape[0] != len(self.views) or not bool((query == query[:1]).all()):
            raise InputError(
                f"OraclePlanner: expected the same query points in each of {len(self.views)} views"
            )
        plan = self.plan(self.record, query[0].numpy())
        for key, value in plan.items():
            tensordict.set(key, value[None].to(tensordict.device))
        self.calls += 1
        return tensordict


def attach_recorded(planner: OraclePlanner, env: Any) -> Any:
    """``env`` (a ``TransformedEnv`` over the real env, e.g. an ``AgentEnv``) with ``planner`` attached to its
    base env and an :class:`OracleRecorder` appended: the planner then plans for ``env``'s episodes."""
    planner.attach(env.base_env)
    env.append_transform(OracleRecorder(planner))
    return env


class OracleRecorder(Transform):
    """Env transform recording each reset and step of the env its :class:`OraclePlanner` is attached to."""

    def __init__(self, planner: OraclePlanner) -> None:
        super().__init__()
        object.__setattr__(self, "planner", planner)  # a reference, not a submodule of the env

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.planner.observe(new_episode=True)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.planner.observe(new_episode=False)
        return next_tensordict


def check_oracle_tasks(
    suite: str, tasks: Sequence[int], expert_factory: Callable[[str, int], ScriptedExpert] = make_expert
) -> None:
    """Refuse oracle plans (an oracle ladder row, or ``eval.compare_oracle``) for a task whose expert cannot
    be restarted mid-episode.

    The oracle (:class:`OraclePlanner`) starts a fresh expert at each replanning state (or, ``lockstep``, at
    the episode's first state and replays the recorded states): that takes a
    :class:`~flip_rl.envs.experts.plan_expert.PlanExpert`, whose plan is a generator driven by the scene it
    reads. All ten LIBERO-10 experts are (``SkillSequenceExpert``), so on LIBERO-10 every task passes; a
    suite or task without a scripted expert, or with another kind of expert, raises :class:`InputError`."""
    for task_id in tasks:
        try:
            expert = expert_factory(suite, int(task_id))
        except (InputError, NotImplementedError) as e:
            raise InputError(f"oracle plans for {suite}/{task_id} need its scripted expert: {e}") from None
        if not isinstance(expert, PlanExpert):
            raise InputError(
                f"oracle plans for {suite}/{task_id}: its expert {type(expert).__name__} is no PlanExpert, so "
                "it cannot be restarted mid-episode (the oracle replays a fresh expert up to each state)"
            )
