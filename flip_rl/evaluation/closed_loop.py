"""Closed-loop evaluation of the acting agent in LIBERO, from LIBERO's fixed initial states.

    result = evaluate_closed_loop(cfg, "runs/tiny/policy", world_model_dir="runs/tiny",
                                  suite="libero_10", tasks=[0, 1], episodes=2, out_dir="runs/tiny/eval")

For each task a TorchRL ``Collector`` runs the :class:`~flip_rl.agents.agent.ActingAgent` in the
LIBERO env (``trajs_per_batch=1``: one complete episode per yield), cycling through the fixed initial
states from ``init_state_offset``. An episode ends at the first successful step or after
``max_episode_steps``. Reported: success per task and overall (with a Wilson 95% interval), mean
episode length, planning / control / simulator time; one mp4 per episode (both camera views, the
current video plan with its flow tracks) when ``video`` is on.

Rendering. With ``eval.render = "agent"`` (the default) the env renders its cameras only at the steps whose
frames the agent reads (its ``"render"`` requests, :mod:`flip_rl.agents.agent`): the same frames, so the
same actions and outcomes as ``"every_step"``, with h / n_action_steps of the renders (a quarter at h = 2,
8 actions per chunk). Episode videos then hold the planning steps' frames only, at ``20 / n_action_steps``
fps (real time).

Workers. With ``eval.workers = N > 1`` a task's episodes run in N LIBERO envs at once, one per worker
process (TorchRL ``ParallelEnv``), and the agent is called once per step on the N stacked observations
(:func:`run_task_parallel`). A worker whose episode ends starts the next init state not yet handed out
(``reset(init_state_id=k)``), so episode k still starts at init state ``init_state_offset + k``.
``init_state_ids`` (per task, e.g. the init states of a policy's training demos) replaces the range from
the offset by an explicit list of init states: LIBERO's fixed ones or random placements.

Seeding. Episode ``(task, init state i)`` has the seed offset ``1000·task + i``. With one worker, torch's
global RNG is seeded ``cfg.seed + offset`` and the planner's seed sequence restarted at
``cfg.planner.seed + offset`` before the episode's first action. With N workers, the agent samples that
episode's row alone from a ``torch.Generator`` seeded ``cfg.seed + offset`` and the planner seed state
``cfg.planner.seed + offset`` (:meth:`~flip_rl.agents.agent.ActingAgent.seed_row`): the same draws,
so an episode's outcome does not depend on the worker count, nor on the episodes running beside it
(for policies and planners whose only randomness is that noise).

Oracle comparison. With ``eval.compare_oracle`` (one worker, world-model plans) the oracle planner plans
beside the agent at each of its planning calls without acting (:mod:`flip_rl.evaluation.plan_compare`): each
episode's record gets the world-model plans' error against the oracle's (``plan_vs_oracle``) and its video
three panels (what happened, the FLIP plan, the oracle plan). Outcomes do not depend on it.

Resume. With an ``out_dir``, every finished episode is appended (one fsynced JSON line) to
``out_dir/episodes.jsonl`` as soon as it ends; its first line records the setting (policy weights,
variant, DDIM steps, task(s), init-state offset, step limit, env and planner settings). A rerun with
the same ``out_dir`` runs only the init states not in the file and pools the rest, so an interrupted
evaluation loses at most the episode in flight and runs none twice. A file of another setting is
refused with one line naming the difference (``restart=True`` moves it aside and starts a new one).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, InitTracker, ParallelEnv, TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from flip_rl.agents.agent import REPLANNED, ActingAgent
from flip_rl.checkpoint import tensors_crc
from flip_rl.config import FlipConfig
from flip_rl.data.language import make_language_encoder
from flip_rl.data.schema import ACTION, FIXTURE_POSE, PIXELS, PIXELS_RENDERED, SIM_STATE
from flip_rl.data.spec import DataSpec
from flip_rl.envs import libero_tasks
from flip_rl.envs.experts import make_expert
from flip_rl.envs.libero import RANDOM_PLACEMENT_BASE, make_libero_env
from flip_rl.errors import InputError
from flip_rl.evaluation.plan_compare import OracleComparison, make_oracle_planner, pool_plan_errors
from flip_rl.evaluation.train_states import check_policy_train_states
from flip_rl.io import exclusive_lock, write_text_atomic
from flip_rl.modules.pretrained import read_provenance
from flip_rl.planners.beam_search import BeamSearchPlanner
from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env
from flip_rl.planners.oracle import check_oracle_tasks
from flip_rl.trainers.policy import load_policy
from flip_rl.viz.media import frame_to_hwc, write_mp4
from flip_rl.viz.plan_video import draw_tracks


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


EPISODES_FILE = "episodes.jsonl"  # in out_dir: the setting's header line, then one line per finished episode
LOG_FORMAT = "flip_rl closed-loop episodes"
LOG_VERSION = 1


def read_episode_log(path: str | Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """The header and the episode records of an episode log (``(None, [])`` when there is none).

    A last line without its newline (a kill mid-append) is not an episode and is ignored."""
    path = Path(path)
    if not path.exists():
        return None, []
    lines = path.read_bytes().split(b"\n")[:-1]  # after the last newline: nothing, or a line cut short
    header, episodes = None, []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"{path}:{n}: not a JSON line (edited or damaged); move the file away") from None
        if n == 1:
            if not isinstance(record, dict) or record.get("format") != LOG_FORMAT:
                raise InputError(
                    f"{path}: not a closed-loop episode log (line 1 is no {LOG_FORMAT!r} header)"
                )
            header = record
        elif isinstance(record, dict) and "task" in record:
            episodes.append(record)
    return header, episodes


def append_line(path: Path, record: dict[str, Any]) -> None:
    """Append one JSON line with a single write, then fsync (a kill leaves at most a partial last line)."""
    data = (json.dumps(record, default=str) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)


def setting_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """``key: file has X, now Y`` for every setting that differs between two log headers' settings."""
    return [
        f"{k}: the file has {saved.get(k, '<missing>')!r}, now {current.get(k, '<missing>')!r}"
        for k in sorted(set(saved) | set(current))
        if saved.get(k, "<missing>") != current.get(k, "<missing>")
    ]


def open_episode_log(
    path: str | Path, setting: dict[str, Any], info: dict[str, Any] | None = None, restart: bool = False
) -> list[dict[str, Any]]:
    """Open (or start) the episode log at ``path`` for ``setting``; the episodes it already holds.

    A log of another setting raises :class:`InputError` naming the first difference, unless ``restart``:
    then it is renamed ``<name>.replaced-<UTC time>`` and a new log starts. A partial last line is cut off.
    ``info`` goes into the header unchecked (checkpoint path, start time)."""
    path = Path(path)
    setting = json.loads(json.dumps(setting, default=str))  # compare what a reread would give
    header, episodes = read_episode_log(path)
    if header is not None:
        diffs = setting_differences(header.get("setting", {}), setting)
        if diffs and not restart:
            more = f" and {len(diffs) - 1} more" if len(diffs) > 1 else ""
            raise InputError(
                f"{path} holds episodes of another setting ({diffs[0]}{more}); use another out_dir, "
                "or move that file away to start anew"
            )
        if diffs:
            path.rename(
                path.with_name(f"{path.name}.replaced-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}")
            )
            header, episodes = None, []
    if header is None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.unlink(missing_ok=True)  # a header line cut short
        record = {"format": LOG_FORMAT, "version": LOG_VERSION, "setting": setting, "info": info or {}}
        append_line(path, record)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)  # the new file's directory entry survives a crash too
        finally:
            os.close(dir_fd)
        return []
    text = path.read_bytes()
    if not text.endswith(b"\n"):  # a line cut short by a kill: drop it before appending
        with open(path, "rb+") as f:
            f.truncate(text.rfind(b"\n") + 1)
            os.fsync(f.fileno())
    return episodes


def make_agent(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    world_model_dir: str | Path | None = None,
    device: str = "cpu",
    record_plans: bool = False,
) -> ActingAgent:
    """The acting agent: the trained policy (+ the beam-search planner over the trained world model)."""
    policy = load_policy(policy_ckpt, device=device, cfg=cfg.policy)
    encoder_name = getattr(policy, "language_encoder_name", None) or cfg.data.language_encoder
    planner = None
    if policy.network.use_flow or policy.network.use_video:
        if world_model_dir is None:
            raise InputError(f"policy variant {policy.cfg.variant!r} plans: give the world model --ckpt-dir")
        # the shapes the planner's env produces: the policy's store's, from the dims its checkpoint saved
        spec = DataSpec.from_policy_dims(policy.dims, f"policy {str(policy_ckpt)!r} dims")
        shapes = WorldShapes.from_spec(spec)
        world_model = load_world_model(world_model_dir, cfg.planner, device=device)
        planner = BeamSearchPlanner(make_world_model_env(world_model, shapes, seed=cfg.seed), cfg.planner)
    return ActingAgent(
        policy,
        planner,
        n_action_steps=cfg.policy.n_action_steps,
        language_encoder=make_language_encoder(encoder_name),
        record_plans=record_plans,
    ).to(device)


class AgentEnv(TransformedEnv):
    """A ``TransformedEnv`` whose ``reset(init_state_id=k)`` starts the episode at init state ``k`` (its base
    env's ``set_init_state_sequence([k])``; the parallel evaluator's per-worker reset kwargs). Without the
    kwarg it resets as its base env does."""

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        init_state_id = kwargs.pop("init_state_id", None)
        if init_state_id is not None:
            self.base_env.set_init_state_sequence([int(init_state_id)])
        return super()._reset(tensordict, **kwargs)


RENDER_SETTINGS = {"agent": "on_request", "every_step": "every_step"}  # eval.render → the env's render


def check_render(render: Any) -> str:
    """``eval.render`` → the env's ``render`` argument (:func:`~flip_rl.envs.libero.make_libero_env`)."""
    if render not in RENDER_SETTINGS:
        raise InputError(
            f"eval.render={render!r}; expected agent (render only the frames the agent reads) or every_step"
        )
    return RENDER_SETTINGS[render]


def make_agent_env(
    cfg: FlipConfig,
    suite: str,
    task_id: int,
    image_size: int,
    init_state_offset: int,
    init_state_ids: Sequence[int] | None = None,
    render: str = "every_step",
) -> AgentEnv:
    """LIBERO task env (views of the config) with an ``is_init`` flag, cycling init states from the offset
    (or through ``init_state_ids``, in that order; ``reset(init_state_id=k)`` picks one, :class:`AgentEnv`).
    ``render``: an ``eval.render`` value; ``"agent"`` renders only the frames the agent asks for (trajectories
    then hold zeros for the others' pixels)."""
    env = make_libero_env(
        suite,
        task_id,
        image_size=image_size,
        views=cfg.env.views,
        settle_steps=cfg.env.settle_steps,
        max_episode_steps=cfg.eval.max_episode_steps or cfg.env.max_episode_steps,
        antialias=cfg.env.antialias,
        object_state=cfg.env.object_state,
        render=check_render(render),
        init_state_mode="cycle",
        group_repeats=1,
        group_id_mode="init_state",  # stamps each step with its init state index ("group_id")
    )
    # the cycle starts at the offset: episodes use init states offset, offset + 1, ... (mod their number)
    env._episode_count = int(init_state_offset)
    if init_state_ids is not None:
        env.set_init_state_sequence(init_state_ids)
    return AgentEnv(env, InitTracker())


def plan_panel(plan: dict[str, Any], j: int, scale: int, tracks: bool = True) -> np.ndarray:
    """Frame ``j`` of a plan's video (its first view, ``scale``× upscaled) under its flow tracks up to ``j``
    (drawn when ``tracks`` and the plan has a flow): one column of :func:`episode_frames`. ``plan``: a
    ``plan_log`` entry, ``{"video": L×V×3×H×W, "flow": V×L×K×2 px (optional)}``."""
    video, flow = plan["video"], plan.get("flow")
    j = min(j, video.shape[0] - 1)
    img = frame_to_hwc(video[j, 0], scale)
    if tracks and flow is not None:
        draw_tracks(img, flow[0].transpose(0, 1), j, scale)
    return img


def episode_frames(
    traj, agent: ActingAgent, scale: int = 2, plans: Sequence[dict[str, Any]] | None = None
) -> list[np.ndarray]:
    """RGB frames of one episode: every camera view, the current video plan's first view at the step executed,
    and (when the plan has flows) the same plan frame under its flow tracks (the dots of a whole grid would
    hide the plan if drawn on the only copy). ``plans``: the episode's plans (default ``agent.plan_log``).
    A trajectory with unrendered steps (``("obs","rendered")`` False) gives its planning steps' frames only
    (:func:`video_fps`).

    Plans compared with the oracle's (``eval.compare_oracle``: entries with an ``"oracle"`` plan,
    :mod:`flip_rl.evaluation.plan_compare`) give three panels instead: what happened (the camera views), the
    world-model (FLIP) plan under its tracks, the oracle plan under its tracks (:func:`plan_panel` each)."""
    pixels = traj.get(PIXELS)  # T×V×3×H×W
    replanned = traj.get(REPLANNED).reshape(-1).tolist()
    every_step = _every_step_rendered(traj)
    plans = list(agent.plan_log if plans is None else plans)
    frames, plan_i, since = [], -1, 0
    for t in range(pixels.shape[0]):
        if replanned[t]:
            plan_i, since = min(plan_i + 1, len(plans) - 1), 0
        if not (every_step or replanned[t]):
            since += 1
            continue
        cols = [frame_to_hwc(pixels[t, v], scale) for v in range(pixels.shape[1])]
        if 0 <= plan_i < len(plans) and "video" in plans[plan_i]:
            plan = plans[plan_i]
            if "oracle" in plan:
                cols += [plan_panel(plan, since, scale), plan_panel(plan["oracle"], since, scale)]
            else:
                cols.append(plan_panel(plan, since, scale, tracks=False))
                if plan.get("flow") is not None:
                    cols.append(plan_panel(plan, since, scale))
        frames.append(np.concatenate(cols, axis=1))
        since += 1
    return frames


VIDEO_FPS = 20  # env steps per second of an episode video with every step's frame


def _every_step_rendered(traj: TensorDictBase) -> bool:
    rendered = traj.get(PIXELS_RENDERED, None)
    return rendered is None or bool(rendered.all())


def video_fps(traj: TensorDictBase, agent: ActingAgent) -> float:
    """Frame rate of :func:`episode_frames`' video of ``traj``: ``VIDEO_FPS``, or ``VIDEO_FPS / n_action_steps``
    when it holds the planning steps only (real time either way)."""
    return float(VIDEO_FPS) if _every_step_rendered(traj) else VIDEO_FPS / agent.n_action_steps


def run_task(
    agent: ActingAgent,
    env,
    episodes: int,
    video_dir: Path | None = None,
    desc: str = "episodes",
    keep: list | None = None,
    *,
    init_states: Sequence[int] | None = None,
    before_episode: Callable[[int], None] | None = None,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``episodes`` complete episodes with a TorchRL ``Collector``; per-episode results.

    ``keep``: a list that receives each episode's trajectory (TensorDict[T], TorchRL layout).
    ``init_states``: the init state of each episode, for envs that do not stamp it (``group_id``).
    ``before_episode(k)`` runs before the agent's first action of episode k (e.g. to seed it);
    ``on_episode(result)`` as soon as an episode's result (and video) is made, before the next one runs."""
    collector = Collector(
        env, agent, frames_per_batch=1, total_frames=-1, trajs_per_batch=1, traj_format="padded"
    )
    out: list[dict[str, Any]] = []
    try:
        bar = tqdm(total=episodes, desc=desc)
        if before_episode is not None:
            before_episode(0)
        t0 = time.perf_counter()
        plan0, ctrl0 = agent.planning_seconds, agent.control_seconds
        agent.plan_log.clear()
        for batch in collector:
            traj = batch[0][batch[0].get(("collector", "mask"))]
            seconds = time.perf_counter() - t0
            flags = traj.get(("next", "success"), None)
            success = bool(flags.any()) if flags is not None else False
            init = init_states[len(out)] if init_states is not None else None
            result = {
                "init_state": int(traj.get("group_id")[0].item()) if "group_id" in traj.keys() else init,
                "success": success,
                "length": int(traj.shape[0]),
                "planning_seconds": agent.planning_seconds - plan0,
                "control_seconds": agent.control_seconds - ctrl0,
                "seconds": seconds,
            }
            result["env_seconds"] = seconds - result["planning_seconds"] - result["control_seconds"]
            if video_dir is not None:
                _write_video(video_dir, desc, result, episode_frames(traj, agent), video_fps(traj, agent))
            out.append(result)
            if on_episode is not None:
                on_episode(result)
            if keep is not None:
                keep.append(traj)
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success'] for r in out)}/{len(out)}")
            if len(out) >= episodes:
                break
            if before_episode is not None:
                before_episode(len(out))
            t0 = time.perf_counter()
            plan0, ctrl0 = agent.planning_seconds, agent.control_seconds
            agent.plan_log.clear()
        bar.close()
    finally:
        collector.shutdown()
    return out


def _write_video(
    video_dir: Path, desc: str, result: dict[str, Any], frames: list[np.ndarray], fps: float
) -> None:
    ok = "ok" if result["success"] else "fail"
    path = video_dir / f"{desc}_init{result['init_state']}_{ok}.mp4"
    write_mp4(path, frames, fps=fps)
    result["video"] = str(path)


def run_task_parallel(
    agent: ActingAgent,
    make_env: Callable[[], EnvBase],
    workers: int,
    init_states: Sequence[int],
    seeds: Callable[[int], tuple[int, int]],
    video_dir: Path | None = None,
    desc: str = "episodes",
    *,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    keep: dict[int, TensorDictBase] | None = None,
    keep_keys: Sequence[Any] = (SIM_STATE, FIXTURE_POSE, ACTION),
) -> list[dict[str, Any]]:
    """Run one episode per init state in ``init_states`` in ``workers`` env processes (TorchRL ``ParallelEnv``
    of ``make_env``, a picklable callable building an :class:`AgentEnv`); per-episode results as
    :func:`run_task`'s, in the order the episodes end.

    The agent is called once per step on the stacked rows (workers×…); a row whose episode ends is reset
    at the next init state not handed out yet, or left out of the following steps (``"_step"`` mask)
    when none is left. ``seeds(i)`` → (policy seed, planner seed) of the episode at init state ``i``
    (:meth:`~flip_rl.agents.agent.ActingAgent.seed_row`). ``seconds`` is the episode's wall-clock
    time, shared with the episodes running beside it. ``on_episode(result)`` runs as each one ends.
    ``keep``: a dict that receives each episode's steps as ``keep[init_state]`` (TensorDict[T] of
    ``keep_keys``: the observation at each step and the action taken there)."""
    queue = [int(i) for i in init_states]
    workers = min(int(workers), len(queue))
    threads = torch.get_num_threads()
    # starts the worker processes and builds their envs (their specs come from them, not from an env here)
    env = ParallelEnv(workers, make_env, num_threads=threads, metadata_from_workers=True)
    out: list[dict[str, Any]] = []
    row_init: list[int | None] = [None] * workers
    row_t0 = [0.0] * workers
    row_frames: list[list[TensorDictBase]] = [[] for _ in range(workers)]
    row_kept: list[list[TensorDictBase]] = [[] for _ in range(workers)]
    row_length = [0] * workers
    row_success = [False] * workers
    active = torch.zeros(workers, dtype=torch.bool)
    bar = tqdm(total=len(queue), desc=desc)

    def start(w: int) -> dict[str, Any]:
        init = queue.pop(0)
        row_init[w], row_t0[w], row_frames[w], row_length[w], row_success[w] = (
            init,
            time.perf_counter(),
            [],
            0,
            False,
        )
        row_kept[w] = []
        agent.seed_row(w, *seeds(init))
        agent.plan_log[:] = [p for p in agent.plan_log if p.get("row") != w]
        active[w] = True
        return {"init_state_id": init}

    def finish(w: int) -> None:
        planning, control = agent.row_seconds(w)
        seconds = time.perf_counter() - row_t0[w]
        result = {
            "init_state": row_init[w],
            "success": row_success[w],
            "length": row_length[w],
            "planning_seconds": planning,
            "control_seconds": control,
            "seconds": seconds,
            "env_seconds": seconds - planning - control,
        }
        if video_dir is not None:
            plans = [p for p in agent.plan_log if p.get("row") == w]
            traj = torch.stack(row_frames[w])
            frames = episode_frames(traj, agent, plans=plans)
            _write_video(video_dir, desc, result, frames, video_fps(traj, agent))
        row_frames[w] = []
        if keep is not None and row_kept[w]:
            keep[int(row_init[w])] = torch.stack(row_kept[w])
        row_kept[w] = []
        out.append(result)
        if on_episode is not None:
            on_episode(result)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r['success'] for r in out)}/{len(out)}")

    try:
        td = env.reset(list_of_kwargs=[start(w) for w in range(workers)])
        while active.any():
            if not active.all():
                td.set("_step", active.clone())
            td = agent(td)
            if "group_id" in td.keys():  # an env that stamps its init state: check it started the one asked
                for w in (active & (torch.tensor(row_length) == 0)).nonzero().reshape(-1).tolist():
                    if int(td.get("group_id")[w].item()) != row_init[w]:
                        raise RuntimeError(
                            f"{desc}: worker {w} was asked for init state {row_init[w]} but started "
                            f"{int(td.get('group_id')[w].item())}"
                        )
            if video_dir is not None:
                for w in active.nonzero().reshape(-1).tolist():
                    row_frames[w].append(
                        td[w].select(PIXELS, REPLANNED, PIXELS_RENDERED, strict=False).clone()
                    )
            if keep is not None:
                for w in active.nonzero().reshape(-1).tolist():
                    row_kept[w].append(td[w].select(*keep_keys).clone())
            td = env.step(td)
            nxt = td.get("next")
            done = nxt.get("done").reshape(workers).cpu() & active
            success = nxt.get("success", None)
            for w in active.nonzero().reshape(-1).tolist():
                row_length[w] += 1
                if success is not None and bool(success[w].any()):
                    row_success[w] = True
            td = step_mdp(td.exclude("_step"), exclude_action=True)
            restart = torch.zeros(workers, dtype=torch.bool)
            kwargs: list[dict[str, Any]] = [{} for _ in range(workers)]
            for w in done.nonzero().reshape(-1).tolist():
                finish(w)
                active[w] = False
                if queue:
                    kwargs[w] = start(w)
                    restart[w] = True
            if restart.any():
                td.set("_reset", restart.reshape(workers, 1))
                td = env.reset(td, list_of_kwargs=kwargs).exclude("_reset")
        bar.close()
    finally:
        agent.unseed_rows()
        env.close(raise_if_closed=False)
        torch.set_num_threads(threads)  # ParallelEnv.close raises this process's thread count
    return out


def summarize(per_task: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Success rates per task and overall with Wilson intervals, mean lengths and time split."""
    tasks = {}
    every = [r for rs in per_task.values() for r in rs]
    for name, rs in per_task.items():
        k = sum(r["success"] for r in rs)
        tasks[name] = {
            "episodes": len(rs),
            "successes": k,
            "success_rate": k / max(len(rs), 1),
            "ci95": wilson_interval(k, len(rs)),
            "mean_length": float(np.mean([r["length"] for r in rs])) if rs else float("nan"),
        }
    k = sum(r["success"] for r in every)
    steps = max(sum(r["length"] for r in every), 1)
    return {
        "tasks": tasks,
        "episodes": len(every),
        "successes": k,
        "success_rate": k / max(len(every), 1),
        "ci95": wilson_interval(k, len(every)),
        "mean_length": float(np.mean([r["length"] for r in every])) if every else float("nan"),
        "planning_seconds": sum(r["planning_seconds"] for r in every),
        "control_seconds": sum(r["control_seconds"] for r in every),
        "env_seconds": sum(r["env_seconds"] for r in every),
        "planning_ms_per_step": 1000 * sum(r["planning_seconds"] for r in every) / steps,
        "control_ms_per_step": 1000 * sum(r["control_seconds"] for r in every) / steps,
    }


# planner settings that change speed only, not what is planned
PLANNER_SPEED_FIELDS = ("lazy_decode", "compile", "max_plan_steps", "video_fps")


def eval_setting(
    cfg: FlipConfig,
    agent: ActingAgent,
    suite: str,
    tasks: Sequence[int],
    init_state_ids: Mapping[int, Sequence[int]] | None = None,
) -> dict[str, Any]:
    """What the episodes' outcomes depend on (the episode log's header, checked on resume): the policy's
    weights and acting settings, the planner's settings and weights, the tasks, init-state offset (or the
    explicit ``init_state_ids`` per task, then recorded in its place), step limit and env settings."""
    setting: dict[str, Any] = {
        "suite": suite,
        "tasks": [int(t) for t in tasks],
        "init_state_offset": int(cfg.eval.init_state_offset),
        "max_episode_steps": int(cfg.eval.max_episode_steps or cfg.env.max_episode_steps),
        "variant": agent.policy.cfg.variant,
        "inference_steps": int(agent.policy.cfg.inference_steps),
        "n_action_steps": int(agent.n_action_steps),
        "policy_weights_crc32": tensors_crc(agent.policy.state_dict()),
        "image_size": int(agent.policy.dims.image_size),
        "views": list(cfg.env.views),
        "settle_steps": int(cfg.env.settle_steps),
        "antialias": bool(cfg.env.antialias),
        "object_state": bool(cfg.env.object_state),
        "seed": int(cfg.seed),
        "planner": None,
    }
    if init_state_ids is not None:
        setting["init_state_offset"] = None
        setting["init_state_ids"] = {str(t): [int(i) for i in init_state_ids.get(int(t), ())] for t in tasks}
    planner = agent.planner
    if planner is not None:
        pcfg = getattr(planner, "config", None)
        fields = dataclasses.asdict(pcfg) if dataclasses.is_dataclass(pcfg) else {}
        setting["planner"] = {
            "type": type(planner).__name__,
            **{k: v for k, v in fields.items() if k not in PLANNER_SPEED_FIELDS},
            "weights_crc32": tensors_crc(planner.state_dict()) if isinstance(planner, nn.Module) else None,
        }
    return setting


def check_init_states(
    suite: str, tasks: Sequence[int], episodes: int, offset: int, num_init_states: Callable[[int], int]
) -> None:
    """Refuse an eval that asks for more episodes per task than the task has init states from the offset."""
    if offset < 0:
        raise InputError(f"eval.init_state_offset={offset}; expected >= 0")
    for task_id in tasks:
        n = int(num_init_states(task_id))
        if offset + episodes > n:
            raise InputError(
                f"{episodes} episodes per task from init state {offset} need init states {offset}-"
                f"{offset + episodes - 1}, but {suite}/{task_id} has {n} (0-{n - 1}): ask for at most "
                f"{max(n - offset, 0)} episodes per task, or a lower eval.init_state_offset"
            )


def check_init_state_ids(
    suite: str,
    tasks: Sequence[int],
    episodes: int,
    init_state_ids: Mapping[int, Sequence[int]],
    num_init_states: Callable[[int], int],
) -> dict[int, list[int]]:
    """The first ``episodes`` distinct init states of each task's ``init_state_ids`` (LIBERO's fixed ids
    0 .. n-1, or random placements from ``RANDOM_PLACEMENT_BASE`` on); an :class:`InputError` for a task with
    fewer, or an id that is neither."""
    out = {}
    for task_id in tasks:
        ids = list(dict.fromkeys(int(i) for i in init_state_ids.get(int(task_id), ())))
        n = int(num_init_states(task_id))
        bad = [i for i in ids if not (0 <= i < n or i >= RANDOM_PLACEMENT_BASE)]
        if bad:
            raise InputError(
                f"{suite}/{task_id}: init state ids {bad} are neither fixed ids 0-{n - 1} nor random "
                f"placements (ids >= {RANDOM_PLACEMENT_BASE})"
            )
        if episodes > len(ids):
            raise InputError(
                f"{episodes} episodes per task, but {suite}/{task_id} has {len(ids)} init states given: ask "
                f"for at most {len(ids)} episodes per task"
            )
        out[int(task_id)] = ids[:episodes]
    return out


def check_policy_tasks(policy_ckpt: str | Path, suite: str, tasks: Sequence[int]) -> None:
    """Refuse a policy checkpoint that records the tasks it was trained on when the eval asks for others."""
    trained = read_provenance(policy_ckpt).get("tasks")
    if not trained:
        return  # written before checkpoints recorded their tasks
    asked = [f"{suite}/{int(t)}" for t in tasks]
    others = [a for a in asked if a not in trained]
    if others:
        raise InputError(
            f"policy checkpoint {policy_ckpt} was trained on task(s) {', '.join(trained)}; the eval asks for "
            f"{', '.join(asked)} ({', '.join(others)} not among them)"
        )


def _libero_init_state_count(suite: str) -> Callable[[int], int]:
    def count(task_id: int) -> int:
        return len(libero_tasks.init_states(suite, int(task_id)))

    return count


def libero_agent_env(
    cfg: FlipConfig, suite: str, image_size: int, offset: int, task_id: int, init_ids: list[int]
) -> AgentEnv:
    """:func:`make_agent_env` with the task and init states last, the ``make_env(task_id, init_state_ids)``
    of :func:`evaluate_closed_loop` once ``functools.partial`` binds the rest (a module-level function, so
    the partial pickles into env worker processes). ``image_size``: H = W of the policy's frames, px;
    ``offset``: the first init state; ``init_ids``: the init states the env cycles through, in order;
    rendering as ``cfg.eval.render``."""
    return make_agent_env(cfg, suite, task_id, image_size, offset, init_ids, render=cfg.eval.render)


def check_workers(workers: Any) -> int:
    """``eval.workers`` as an int >= 1, or an :class:`InputError` naming it."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(
            f"eval.workers={workers!r}; expected an int >= 1 (1: the episodes one after another in this "
            "process, N: N env worker processes)"
        )
    return workers


def check_one_worker(workers: Any, what: str) -> int:
    """``eval.workers`` (:func:`check_workers`) when it is 1, else an :class:`InputError`: ``what`` (e.g.
    ``"eval.planner=oracle"``) plans in this process for one env."""
    workers = check_workers(workers)
    if workers != 1:
        raise InputError(f"{what} plans in this process for one env: eval.workers must be 1, got {workers!r}")
    return workers


def check_compare_oracle(cfg: FlipConfig, agent: ActingAgent | None = None) -> None:
    """Refuse ``eval.compare_oracle`` where there is no world-model plan to compare, or more than one env:
    ``eval.planner`` other than ``world_model``, an ``agent`` whose policy takes no plan (once it is known),
    ``eval.workers`` > 1 (:func:`check_one_worker`)."""
    if not cfg.eval.compare_oracle:
        return
    if cfg.eval.planner != "world_model":
        raise InputError(
            f"eval.compare_oracle compares world-model plans with the oracle's, but eval.planner="
            f"{cfg.eval.planner!r}; expected world_model (or eval.compare_oracle=false)"
        )
    if agent is not None and not agent.needs_plan:
        raise InputError(
            f"eval.compare_oracle compares world-model plans with the oracle's, but policy variant "
            f"{agent.policy.cfg.variant!r} takes no plan; expected an f, v or fv policy (or "
            "eval.compare_oracle=false)"
        )
    check_one_worker(cfg.eval.workers, "eval.compare_oracle")


def _run_tasks(
    cfg: FlipConfig,
    agent: ActingAgent,
    suite: str,
    tasks: Sequence[int],
    wanted: Mapping[int, list[int]],
    video_dir: Path | None,
    done: list[dict[str, Any]],
    make_env: Callable[[int, list[int]], Any],
    record: Callable[[dict[str, Any]], None] | None,
    workers: int = 1,
    compare: OracleComparison | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """Per task, the episodes of its ``wanted`` init states: those in ``done`` (an earlier run's), then
    the rest run here (one env per task, closed after; ``workers`` > 1: that many env processes, with
    ``make_env`` picklable), each passed to ``record`` as it ends. ``compare``: the agent's plan hook
    comparing its plans with the oracle's (one worker; its envs attached by ``make_env``), whose
    ``plan_vs_oracle`` goes into each episode's result."""
    per_task: dict[str, list[dict[str, Any]]] = {}
    for task_id in tasks:
        key = f"{suite}/{task_id}"
        have: dict[int, dict[str, Any]] = {}
        for r in done:
            if r.get("task") == key and r.get("init_state") in wanted[task_id]:
                have.setdefault(int(r["init_state"]), r)
        todo = [i for i in wanted[task_id] if i not in have]
        new: list[dict[str, Any]] = []
        if todo:
            if video_dir is not None:
                for i in todo:  # a video of an episode whose record a kill cut off
                    for stale in video_dir.glob(f"task{task_id}_init{i}_*.mp4"):
                        stale.unlink()

            def seeds(init: int, task_id: int = task_id) -> tuple[int, int]:
                # each episode's own seeds (module docstring): it acts as it would in any run
                episode_seed = 1000 * int(task_id) + int(init)
                return cfg.seed + episode_seed, cfg.planner.seed + episode_seed

            def seed(k: int, todo: list[int] = todo) -> None:
                policy_seed, planner_seed = seeds(todo[k])
                torch.manual_seed(policy_seed)
                if hasattr(agent.planner, "reset_seed"):
                    agent.planner.reset_seed(planner_seed)
                if compare is not None:
                    compare.clear()

            def on_episode(result: dict[str, Any], key: str = key) -> None:
                result["task"] = key
                if compare is not None:  # the oracle's time is no part of the episode's
                    result["plan_vs_oracle"] = compare.episode_record()
                    result["compare_seconds"] = compare.seconds
                    result["seconds"] -= compare.seconds
                    result["env_seconds"] -= compare.seconds
                if record is not None:
                    record(result)

            if min(workers, len(todo)) > 1:
                new = run_task_parallel(
                    agent,
                    functools.partial(make_env, task_id, todo),
                    workers,
                    todo,
                    seeds,
                    video_dir,
                    desc=f"task{task_id}",
                    on_episode=on_episode,
                )
            else:
                env = make_env(task_id, todo)
                try:
                    new = run_task(
                        agent,
                        env,
                        len(todo),
                        video_dir,
                        desc=f"task{task_id}",
                        init_states=todo,
                        before_episode=seed,
                        on_episode=on_episode,
                    )
                finally:
                    env.close()
        per_task[key] = sorted(
            [*have.values(), *new], key=lambda r: (r.get("init_state") is None, r.get("init_state") or 0)
        )
    return per_task


def evaluate_closed_loop(
    cfg: FlipConfig,
    policy_ckpt: str | Path,
    world_model_dir: str | Path | None = None,
    *,
    suite: str | None = None,
    tasks: list[int] | None = None,
    episodes: int | None = None,
    out_dir: str | Path | None = None,
    agent: ActingAgent | None = None,
    restart: bool = False,
    make_env: Callable[[int, list[int]], Any] | None = None,
    num_init_states: Callable[[int], int] | None = None,
    init_state_ids: Mapping[int, Sequence[int]] | None = None,
    oracle: Any = None,
) -> dict[str, Any]:
    """Success of the agent on ``tasks`` of ``suite`` (defaults from ``cfg.env`` / ``cfg.eval``), one
    episode per init state ``init_state_offset, ..., init_state_offset + episodes - 1`` of each task, or
    per init state of the first ``episodes`` of ``init_state_ids[task_id]`` (fixed ids or random
    placements, :func:`check_init_state_ids`) when given.

    ``agent`` replaces the one built from ``policy_ckpt`` / ``world_model_dir`` (e.g. with another planner).
    With ``out_dir``: each finished episode goes to ``out_dir/episodes.jsonl`` at once, a rerun continues
    where that file ends (module docstring; ``restart`` starts a new file when it holds another setting),
    and ``out_dir/closed_loop.json`` (the pooled result) and the episode videos are written.
    ``make_env(task_id, init_state_ids)`` and ``num_init_states(task_id)`` replace LIBERO's (tests; with
    ``cfg.eval.workers > 1``, ``make_env`` must be picklable and build an :class:`AgentEnv`).

    With ``cfg.eval.compare_oracle`` (one worker, world-model plans) the oracle planner plans beside the agent
    at each of its planning calls without acting (:mod:`flip_rl.evaluation.plan_compare`): each episode's
    record gets ``plan_vs_oracle``, the result its pooled means, the videos the oracle plan's panel.
    ``oracle`` replaces the :class:`~flip_rl.planners.oracle.OraclePlanner` built for it (tests); its
    ``expert_factory`` (default LIBERO's scripted experts) is checked first (:func:`check_oracle_tasks`).
    """
    suite = suite or cfg.env.suite
    tasks = [int(t) for t in (cfg.env.tasks if tasks is None else tasks)]
    episodes = int(cfg.eval.episodes_per_task if episodes is None else episodes)
    if episodes < 1:
        raise InputError(f"episodes={episodes}; expected >= 1")
    offset = int(cfg.eval.init_state_offset)
    workers = check_workers(cfg.eval.workers)
    check_render(cfg.eval.render)
    check_compare_oracle(cfg)
    if cfg.eval.compare_oracle:
        check_oracle_tasks(suite, tasks, getattr(oracle, "expert_factory", make_expert))
    count = num_init_states or _libero_init_state_count(suite)
    if init_state_ids is None:
        check_init_states(suite, tasks, episodes, offset, count)
        wanted = {t: list(range(offset, offset + episodes)) for t in tasks}
    else:
        wanted = check_init_state_ids(suite, tasks, episodes, init_state_ids, count)
    check_policy_tasks(policy_ckpt, suite, tasks)
    check_policy_train_states(
        cfg, policy_ckpt, suite, tasks, episodes, None if init_state_ids is None else wanted
    )
    out = Path(out_dir) if out_dir is not None else None
    video_dir = out / "videos" if (out is not None and cfg.eval.video) else None
    if agent is None:
        agent = make_agent(cfg, policy_ckpt, world_model_dir, device=cfg.device)
    agent.record_plans = video_dir is not None
    if make_env is None:
        make_env = functools.partial(libero_agent_env, cfg, suite, agent.policy.dims.image_size, offset)
    compare = None
    if cfg.eval.compare_oracle:
        check_compare_oracle(cfg, agent)
        built = oracle is None
        compare = OracleComparison(make_oracle_planner(cfg, agent.policy.dims) if built else oracle)
        make_env = compare.wrap_make_env(make_env)
        agent.plan_hook = compare

    threads = torch.get_num_threads()
    if cfg.policy.acting_threads > 0 and str(cfg.device).startswith("cpu"):
        torch.set_num_threads(cfg.policy.acting_threads)
    done: list[dict[str, Any]] = []
    try:
        if out is None:
            per_task = _run_tasks(
                cfg, agent, suite, tasks, wanted, video_dir, [], make_env, None, workers, compare
            )
        else:
            out.mkdir(parents=True, exist_ok=True)
            log = out / EPISODES_FILE
            with exclusive_lock(out / f".{EPISODES_FILE}.lock", "closed-loop evaluation", wait=False):
                setting = eval_setting(cfg, agent, suite, tasks, init_state_ids)
                info = {
                    "policy_ckpt": str(policy_ckpt),
                    "workers": workers,  # not a setting: outcomes do not depend on it
                    "render": cfg.eval.render,  # nor on this
                    "compare_oracle": bool(cfg.eval.compare_oracle),  # nor on this
                    "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                }
                done = open_episode_log(log, setting, info, restart=restart)
                per_task = _run_tasks(
                    cfg,
                    agent,
                    suite,
                    tasks,
                    wanted,
                    video_dir,
                    done,
                    make_env,
                    lambda r: append_line(log, r),
                    workers,
                    compare,
                )
    finally:
        torch.set_num_threads(threads)
        if compare is not None:
            agent.plan_hook = None
            if built:
                compare.oracle.close()
    pooled = {id(r) for r in done}
    result = {
        "variant": agent.policy.cfg.variant,
        "suite": suite,
        "inference_steps": agent.policy.cfg.inference_steps,
        "n_action_steps": agent.n_action_steps,
        "init_state_offset": offset if init_state_ids is None else None,
        **(
            {}
            if init_state_ids is None
            else {"init_state_ids": {f"{suite}/{t}": ids for t, ids in wanted.items()}}
        ),
        "resumed": sum(id(r) in pooled for rs in per_task.values() for r in rs),
        **summarize(per_task),
        "per_episode": per_task,
    }
    compared = pool_plan_errors(r for rs in per_task.values() for r in rs)
    if compared is not None:  # episodes compared with the oracle's plans (eval.compare_oracle)
        result["plan_vs_oracle"] = compared
    if out is not None:
        write_text_atomic(out / "closed_loop.json", json.dumps(result, indent=2))
    return result
