"""Scripted-expert demonstrations for LIBERO, collected with a TorchRL collector, written as LIBERO HDF5.

    flip-rl collect --suite libero_10 --task 0 1 --episodes 10 --image-size 64 --out demos/

Per task: the expert runs in a camera-less env (physics only) through ``torchrl.collectors.Collector``
over LIBERO's fixed init states (from ``--init-state-offset``); an episode ends at its first successful
step (LIBERO's rule), at the step limit, or shortly after the expert has finished its plan. Successful
episodes are re-rendered from their saved states at the requested size/views and appended to
``<out>/<task>_demo.hdf5``; failures go, labelled, to ``<out>/failures/<task>_failures.hdf5`` (same layout).
Every append is atomic (copy, add, rename), so an interrupted run leaves complete files, and a rerun
skips the init states already used (successes and failures) and adds only the missing episodes; it also
removes the temporary copies (``.<file>.*.tmp``) a run killed mid-append left (readers never list them).
One collection per output file at a time.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import StepCounter, TransformedEnv
from tqdm import tqdm

from flip_rl.config import CollectConfig, EnvConfig, load_config
from flip_rl.data.hdf5 import append_libero_hdf5, demo_names, episode_from_rows, libero_header
from flip_rl.data.schema import (
    ACTION,
    DONE,
    EXPERT_ACTION,
    EXPERT_EXECUTED_ACTION,
    FIXTURE_POSE,
    INIT_STATE_ID,
    PIXELS,
    PROPRIO,
    SIM_STATE,
    STEP_COUNT,
    SUCCESS,
    TRAJ_IDS,
)
from flip_rl.envs.experts import make_expert
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.envs.fixtures import fixture_names, xml_with_fixture_poses
from flip_rl.envs.libero import RANDOM_PLACEMENT_BASE, make_libero_env
from flip_rl.envs.libero_tasks import get_task, init_states
from flip_rl.envs.replay import StateRenderer
from flip_rl.errors import InputError, PartialEpisodeError
from flip_rl.io import remove_stale_temporaries
from flip_rl.rollouts.ray_backend import check_backend, make_ray_collector, require_ray

ExpertFactory = Callable[[str, int], ScriptedExpert]


class _Identity(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


PLACEMENTS = ("fixed", "random")


def check_placements(placements: str) -> str:
    """``collect.placements``: ``fixed`` (LIBERO's init states) or ``random`` (fresh seeded placements)."""
    if placements not in PLACEMENTS:
        raise InputError(f"collect.placements={placements!r}; expected one of {list(PLACEMENTS)}")
    return placements


def expert_action_policy(noisy: bool = False) -> TensorDictModule:
    """The policy that follows the expert: copies the env's ``"expert_action"`` (``noisy``: its
    ``"expert_executed_action"``, the same with exploration noise) into ``"action"``.

    The expert itself lives in the env (``make_libero_env(..., expert=...)``), where it can read the
    privileged state, so this policy has no state and works in any collector and process.
    """
    key = EXPERT_EXECUTED_ACTION if noisy else EXPERT_ACTION
    return TensorDictModule(_Identity(), in_keys=[key], out_keys=[ACTION])


@dataclass
class ExpertEnvFactory:
    """Builds a camera-less LIBERO env with the task's scripted expert inside, starting at ``init_state_ids``,
    with TorchRL's ``StepCounter`` (``"step_count"``: 0 at each reset), by which :func:`check_whole_episode`
    tells a whole episode from a part of one.

    Picklable, so TorchRL's multi-process collectors can build one per worker.
    """

    suite: str
    task_id: int
    init_state_ids: list[int]
    settle_steps: int = 20
    max_steps: int = 1000
    idle_steps: int = 20
    env_kwargs: dict | None = None
    expert_factory: ExpertFactory | None = None
    expert_noise: float | list[float] = 0.0
    expert_noise_correlation: float = 0.9
    object_state: bool = False  # proprio followed by LIBERO's object-state vector (env.object_state)
    # registered start states (ids >= START_STATE_BASE): id -> (flattened MuJoCo state, fixture poses K×7)
    start_states: dict[int, tuple[Any, Any]] | None = None

    def __call__(self) -> Any:
        factory = make_expert if self.expert_factory is None else self.expert_factory
        env = make_libero_env(
            self.suite,
            self.task_id,
            views=(),
            settle_steps=self.settle_steps,
            max_episode_steps=self.max_steps,
            env_kwargs=self.env_kwargs,
            expert=factory(self.suite, self.task_id),
            expert_idle_steps=self.idle_steps,
            expert_noise=self.expert_noise,
            expert_noise_correlation=self.expert_noise_correlation,
            object_state=self.object_state,
        )
        for index, (state, pose) in (self.start_states or {}).items():
            env.register_start_state(index, state, pose)
        env.set_init_state_sequence(self.init_state_ids)
        return with_step_count(env)


def with_step_count(env: Any) -> TransformedEnv:
    """``env`` with TorchRL's ``StepCounter`` writing :data:`~flip_rl.data.schema.STEP_COUNT` (no step limit)."""
    return TransformedEnv(env, StepCounter(step_count_key=STEP_COUNT))


def make_episode_collector(
    env_factories: Sequence[Callable[[], Any]],
    policy: Any,
    *,
    frames_per_batch: int,
    backend: str = "mp",
) -> Any:
    """A TorchRL collector over ``env_factories`` (one env each) that yields one whole episode per batch
    (``trajs_per_batch=1``, ``traj_format="cat"``), until the caller stops iterating.

    One factory: a ``Collector`` in this process. Several: a ``MultiSyncCollector``, one process per factory.
    Not the ``MultiAsyncCollector``: its workers keep collecting while the caller handles a batch, and
    torchrl 0.15's worker drops the batch it could not hand over within a second (``_runner.py``: a
    ``queue.Full`` on its one-slot queue, then it collects the next one), so a caller that renders and writes
    each episode loses frames, and the trajectories assembled from the rest are tails or have holes. The
    synchronous workers collect a batch only when asked. ``backend="ray"``: TorchRL's ``RayCollector``
    (:mod:`flip_rl.rollouts.ray_backend`).
    """
    if backend == "ray":
        return make_ray_collector(env_factories, policy, frames_per_batch=frames_per_batch)
    kwargs = dict(frames_per_batch=frames_per_batch, total_frames=-1, trajs_per_batch=1, traj_format="cat")
    if len(env_factories) == 1:
        return Collector(env_factories[0](), policy, auto_register_policy_transforms=False, **kwargs)
    # the policy comes from a factory in each worker: a stateless policy has no weights to sync, and the
    # SharedMemWeightSyncScheme TorchRL makes for an nn.Module policy outlives shutdown(); its __del__ at
    # interpreter exit starts a queue thread and hangs the process (torchrl 0.15)
    return MultiSyncCollector(
        list(env_factories), policy_factory=_PolicyFactory(policy), cat_results="stack", **kwargs
    )


@dataclass
class _PolicyFactory:
    """Hands each collector worker (a pickled copy of) a policy that has no weights to sync."""

    policy: Any

    def __call__(self) -> Any:
        return self.policy


def check_whole_episode(traj: TensorDictBase, task: str) -> None:
    """Raise a :class:`~flip_rl.errors.PartialEpisodeError` unless ``traj`` (flat, T steps, as the collector
    yields it) is one whole episode: one collector trajectory and one init state, steps 0 .. T-1 counted
    from its reset (``"step_count"``), and done at its last step and nowhere before."""
    if traj.batch_dims != 1 or traj.batch_size[0] == 0:
        raise PartialEpisodeError(
            f"{task}: collected trajectory of shape {tuple(traj.batch_size)}; expected T >= 1 steps"
        )
    t = traj.batch_size[0]
    ids = traj.get(INIT_STATE_ID).reshape(t)
    problems = []
    if (ids != ids[0]).any():
        problems.append(f"it holds rows of init states {sorted(set(ids.tolist()))}")
    traj_ids = traj.get(TRAJ_IDS, None)
    if traj_ids is not None and (traj_ids.reshape(t) != traj_ids.reshape(t)[0]).any():
        problems.append(
            f"it holds rows of collector trajectories {sorted(set(traj_ids.reshape(t).tolist()))}"
        )
    steps = traj.get(STEP_COUNT, None)
    if steps is None:
        problems.append(
            f"it has no {STEP_COUNT!r} entry (the env needs TorchRL's StepCounter: with_step_count)"
        )
    else:
        steps = steps.reshape(t)
        if int(steps[0]) != 0:
            problems.append(f"it starts at step {int(steps[0])}, not at its reset (its head is missing)")
        jumps = (steps[1:] != steps[:-1] + 1).nonzero().reshape(-1)
        if len(jumps):
            i = int(jumps[0]) + 1
            problems.append(
                f"its steps jump from {int(steps[i - 1])} to {int(steps[i])} at row {i} (frames are missing)"
            )
    done = traj.get(DONE).reshape(t)
    if not bool(done[-1]):
        problems.append("its last step is not done (its tail is missing)")
    early = done[:-1].nonzero().reshape(-1)
    if len(early):
        problems.append(f"it is done at row {int(early[0])}, before its last row (several episodes)")
    if problems:
        raise PartialEpisodeError(
            f"{task}: init state {int(ids[0])}: the collected trajectory of {t} steps is not one whole episode: "
            + "; ".join(problems)
            + "; it was not written (the episodes written before it are kept)"
        )


def _default_expert_factory(suite: str, task_id: int) -> ScriptedExpert:
    return make_expert(suite, task_id)


def _problem_info(bddl_file: str) -> dict[str, str]:
    from libero.libero.envs import bddl_utils

    return bddl_utils.get_problem_info(bddl_file)


def _used_init_states(path: Path) -> set[int]:
    if not path.exists():
        return set()
    with h5py.File(path, "r") as f:
        data = f["data"]
        return {
            int(data[d].attrs["init_state_id"]) for d in demo_names(data) if "init_state_id" in data[d].attrs
        }


def _num_demos(path: Path) -> int:
    if not path.exists():
        return 0
    with h5py.File(path, "r") as f:
        return len(demo_names(f["data"]))


def _rows_from_trajectory(traj: TensorDictBase) -> TensorDict:
    """A collected trajectory (flat, T steps) → schema rows without pixels: obs before each action.

    With exploration noise the rows' ``"action"`` is the expert's clean action (the label) and
    ``"expert_executed_action"`` the one the env executed.
    """
    t = traj.batch_size[0]
    rows = TensorDict(
        {
            PROPRIO: traj.get(PROPRIO).clone(),
            SIM_STATE: traj.get(SIM_STATE).clone(),
            ACTION: traj.get(ACTION).clone(),
            SUCCESS: traj.get(("next", SUCCESS)).reshape(t).clone(),
        },
        batch_size=[t],
    )
    if EXPERT_EXECUTED_ACTION in traj.keys():
        rows.set(EXPERT_EXECUTED_ACTION, traj.get(ACTION).clone())
        rows.set(ACTION, traj.get(EXPERT_ACTION).clone())
    return rows


def collect_task(
    suite: str,
    task_id: int,
    episodes: int,
    out: str | Path,
    *,
    image_size: int = 64,
    views: Sequence[str] = ("agentview", "robot0_eye_in_hand"),
    init_state_offset: int = 0,
    env_cfg: EnvConfig | None = None,
    collect_cfg: CollectConfig | None = None,
    expert_factory: ExpertFactory | None = None,
    env_kwargs: dict | None = None,
    progress: bool = True,
    position: int = 0,
    workers: int = 1,
    start_states: dict[int, tuple[Any, Any]] | None = None,
) -> dict[str, Any]:
    """Collect up to ``episodes`` successful demos of one task (module docstring). Returns a summary dict.

    ``start_states`` (id >= ``START_STATE_BASE`` -> (flattened MuJoCo state, fixture poses K×7)): start the
    expert from these states instead of LIBERO's init states, each tried once and without settle steps (e.g.
    states a policy reached, mid-motion: :mod:`flip_rl.rollouts.recovery`).

    ``workers > 1`` runs that many env processes through TorchRL's ``MultiSyncCollector`` (each with
    its own share of the init states; :func:`make_episode_collector`); ``collect_cfg.backend="ray"`` runs
    ``workers`` Ray actors through TorchRL's ``RayCollector`` instead (:mod:`flip_rl.rollouts.ray_backend`).
    Episodes are re-rendered and written here, in this process. Each trajectory is checked to be one whole
    episode before it is written (:func:`check_whole_episode`: a :class:`~flip_rl.errors.PartialEpisodeError`
    otherwise, the files keeping what was written before).
    """
    env_cfg = env_cfg or EnvConfig()
    collect_cfg = collect_cfg or CollectConfig()
    backend = check_backend(collect_cfg.backend)
    if backend == "ray":
        require_ray()  # before any env is built
    if episodes < 0:
        raise InputError(f"--episodes must be >= 0, got {episodes}")
    task = get_task(suite, task_id)
    out = Path(out)
    demo_path = out / f"{task.name}_demo.hdf5"
    fail_path = out / "failures" / f"{task.name}_failures.hdf5"
    for path in (demo_path, fail_path):  # copies left by a run killed mid-append (never read as data)
        remove_stale_temporaries(path)
    have = _num_demos(demo_path)
    need = max(0, episodes - have)
    summary = {
        "task": task.name,
        "file": str(demo_path),
        "had": have,
        "added": 0,
        "failures": 0,
        "attempts": 0,
        "collector": None,
    }
    if need == 0:
        return summary
    used = _used_init_states(demo_path) | _used_init_states(fail_path)
    placements = check_placements(collect_cfg.placements)
    if start_states is not None:  # registered start states: each tried once, in id order
        n_states = len(start_states)
        candidates = [i for i in sorted(start_states) if i not in used]
    elif placements == "random":  # fresh placements by LIBERO's sampler, seeded by the id: never run out
        first = RANDOM_PLACEMENT_BASE + int(init_state_offset)
        n_states = first + len(used) + max(need, need * int(collect_cfg.max_attempts_factor))
        candidates = [i for i in range(first, n_states) if i not in used]
    else:
        n_states = len(init_states(suite, task_id))
        candidates = [i for i in range(int(init_state_offset), n_states) if i not in used]
    if start_states is None:
        candidates = candidates[: max(need, need * int(collect_cfg.max_attempts_factor))]
    if not candidates:
        raise InputError(
            f"{task.name}: no unused init states left from offset {init_state_offset} "
            f"({n_states} in all, {len(used)} used); use another --init-state-offset"
        )

    expert_name = type((expert_factory or _default_expert_factory)(suite, task_id)).__name__
    noisy = any(float(v) > 0 for v in collect_cfg.action_noise)
    factories = [
        ExpertEnvFactory(
            suite,
            task_id,
            candidates[k :: max(1, workers)],
            settle_steps=env_cfg.settle_steps if start_states is None else 0,  # a start state is mid-motion
            max_steps=collect_cfg.max_steps,
            idle_steps=collect_cfg.steps_after_finished,
            env_kwargs=env_kwargs,
            expert_factory=expert_factory,
            expert_noise=list(collect_cfg.action_noise),
            expert_noise_correlation=collect_cfg.action_noise_correlation,
            object_state=env_cfg.object_state,
            start_states=None
            if start_states is None
            else {i: start_states[i] for i in candidates[k :: max(1, workers)]},
        )
        for k in range(min(max(1, workers), len(candidates)))
    ]
    collector = make_episode_collector(
        factories, expert_action_policy(noisy), frames_per_batch=collect_cfg.frames_per_batch, backend=backend
    )
    summary["collector"] = type(collector).__name__
    renderer = StateRenderer(suite, task_id, image_size=image_size, views=views, antialias=env_cfg.antialias)
    info = _problem_info(task.bddl_file)
    header = libero_header(
        bddl_file=task.bddl_file,
        language=task.language,
        problem_name=info["problem_name"],
        domain_name=info["domain_name"],
        image_size=image_size,
        views=views,
    )
    scene_xml = renderer.raw_env.env.model.get_xml()  # the scene's MJCF; each episode places its fixtures
    names = fixture_names(renderer.sim.model)
    seen: set[int] = set()
    bar = tqdm(
        total=need, desc=f"collect {task.name[:40]}", unit="demo", disable=not progress, position=position
    )
    try:
        for traj in collector:
            check_whole_episode(traj, task.name)  # never write a part of an episode
            init_id = int(traj.get(INIT_STATE_ID)[0].item())
            if init_id in seen:  # a worker that ran out of init states started its list again
                continue
            seen.add(init_id)
            summary["attempts"] += 1
            rows = _rows_from_trajectory(traj)
            success = bool(rows.get(SUCCESS)[-1])
            poses = traj.get(FIXTURE_POSE)[0].numpy()  # where this episode's env placed its jointless bodies
            renderer.set_fixture_poses(poses)
            frames = renderer.render_rgb(rows.get(SIM_STATE).numpy())  # T×V×H×W×3 upright
            model_file = xml_with_fixture_poses(scene_xml, names, poses)
            rows.set(PIXELS, torch.from_numpy(frames).permute(0, 1, 4, 2, 3).contiguous())
            attrs = {"init_state_id": init_id, "expert": expert_name, "success": success}
            if noisy:
                attrs["action_noise"] = [float(v) for v in collect_cfg.action_noise]
                attrs["action_noise_correlation"] = float(collect_cfg.action_noise_correlation)
            if not success:
                # (the collector may already have started the next episode: judge from the trajectory)
                ended_early = rows.batch_size[0] < collect_cfg.max_steps
                attrs["failure"] = "expert finished without success" if ended_early else "step limit"
            episode = episode_from_rows(
                rows, views=views, model_file=model_file, success=success, attrs=attrs
            )
            if success:
                append_libero_hdf5(demo_path, [episode], header)
                summary["added"] += 1
                bar.update(1)
            else:
                append_libero_hdf5(fail_path, [episode], header)
                summary["failures"] += 1
            bar.set_postfix(
                attempts=summary["attempts"], failures=summary["failures"], length=rows.batch_size[0]
            )
            if summary["added"] >= need or summary["attempts"] >= len(candidates):
                break
    finally:
        bar.close()
        collector.shutdown()
        renderer.close()
    return summary


def collect_demos(
    suite: str,
    tasks: Sequence[int],
    episodes: int,
    image_size: int,
    views: Sequence[str],
    out: str | Path,
    *,
    init_state_offset: int = 0,
    workers: int = 1,
    env_cfg: EnvConfig | None = None,
    collect_cfg: CollectConfig | None = None,
    expert_factory: ExpertFactory | None = None,
    env_kwargs: dict | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> list[Path]:
    """Collect demos for several tasks, one after the other; returns the demo files
    (``<out>/<task>_demo.hdf5``). ``workers``: env processes per task (see :func:`collect_task`)."""
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    summaries = (
        collect_task(
            suite,
            int(t),
            episodes,
            out,
            image_size=image_size,
            views=list(views),
            init_state_offset=init_state_offset,
            env_cfg=env_cfg,
            collect_cfg=collect_cfg,
            expert_factory=expert_factory,
            env_kwargs=env_kwargs,
            progress=progress,
            workers=workers,
        )
        for t in tasks
    )
    files = []
    for s in summaries:
        log(
            f"{s['file']}: {s['had'] + s['added']} demos ({s['added']} new, {s['failures']} failures kept in "
            f"failures/, {s['attempts']} attempts)"
        )
        if s["had"] + s["added"] < episodes:
            log(f"warning: {s['task']}: only {s['had'] + s['added']}/{episodes} successful episodes")
        files.append(Path(s["file"]))
    return files


def cli_collect(args: argparse.Namespace) -> int:
    """``flip-rl collect --suite S --task I [J ...] --episodes N --image-size P --views ... --out DIR
    [env.* / collect.* overrides, e.g. collect.backend=ray]``."""
    if args.image_size <= 0:
        raise InputError(f"--image-size must be positive, got {args.image_size}")
    cfg = load_config(getattr(args, "preset", "tiny"), getattr(args, "overrides", None))
    files = collect_demos(
        args.suite,
        args.task,
        args.episodes,
        args.image_size,
        args.views,
        args.out,
        init_state_offset=args.init_state_offset,
        workers=args.workers,
        env_cfg=cfg.env,
        collect_cfg=cfg.collect,
    )
    complete = all(_num_demos(f) >= args.episodes for f in files)
    return 0 if complete else 1
