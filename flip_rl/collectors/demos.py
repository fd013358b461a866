"""Scripted-expert demonstrations for LIBERO, collected with a TorchRL collector, written as LIBERO HDF5.

    flip-rl collect --suite libero_10 --task 0 1 --episodes 10 --image-size 64 --out demos/

Per task: the expert runs in a camera-less env (physics only) through ``torchrl.collectors.Collector``
over LIBERO's fixed init states (from ``--init-state-offset``); an episode ends at its first successful
step (LIBERO's rule), at the step limit, or shortly after the expert has finished its plan. Successful
episodes are re-rendered from their saved states at the requested size/views and appended to
``<out>/<task>_demo.hdf5``; failures go, labelled, to ``<out>/failures/<task>_failures.hdf5`` (same layout).
Every append is atomic (copy, add, rename), so an interrupted run leaves complete files, and a rerun
skips the init states already used (successes and failures) and adds only the missing episodes.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.tensor_specs import Composite

from flip_rl.config import CollectConfig, EnvConfig
from flip_rl.data.hdf5 import append_libero_hdf5, demo_names, episode_from_rows, libero_header
from flip_rl.data.schema import ACTION, PIXELS, PROPRIO, SIM_STATE, SUCCESS
from flip_rl.envs.experts.base import ScriptedExpert
from flip_rl.errors import InputError

ExpertFactory = Callable[[str, int], ScriptedExpert]


class ExpertPolicy(TensorDictModuleBase):
    """A scripted expert as a TorchRL policy: writes ``"action"`` (7, float32) from the env's raw obs.

    The expert reads privileged state, so the policy holds the env (same process) and hands the expert
    ``env.raw_env`` at each new episode and ``env.last_raw_obs`` at each step.
    """

    def __init__(self, env: Any, expert: ScriptedExpert):
        super().__init__()
        self.in_keys = ["init_state_id"]
        self.out_keys = ["action"]
        self.spec = Composite(action=env.action_spec.clone())
        # TorchRL's collector calls the policy once while it is built, to learn its outputs: until
        # ``armed`` is set, calls return a no-op action and do not advance the expert
        self.armed = False
        self.env = env
        self.expert = expert
        self._episode: int | None = None
        self.steps_since_finished = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.armed:
            tensordict.set("action", self.env.action_spec.zero())
            return tensordict
        if self._episode != self.env._episode_count:  # a reset happened since the last call
            self._episode = self.env._episode_count
            self.expert.reset(self.env.raw_env)
            self.steps_since_finished = 0
        action = np.asarray(self.expert.act(self.env.last_raw_obs), dtype=np.float64).reshape(-1)
        if self.expert.finished:
            self.steps_since_finished += 1
        tensordict.set("action", torch.as_tensor(np.clip(action, -1.0, 1.0), dtype=torch.float32))
        return tensordict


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
    """A collected trajectory (flat, T steps) → schema rows without pixels: obs before each action."""
    t = traj.batch_size[0]
    return TensorDict(
        {
            PROPRIO: traj.get(("obs", "proprio")).clone(),
            SIM_STATE: traj.get(("obs", "sim_state")).clone(),
            ACTION: traj.get("action").clone(),
            SUCCESS: traj.get(("next", "success")).reshape(t).clone(),
        },
        batch_size=[t],
    )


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
) -> dict[str, Any]:
    """Collect up to ``episodes`` successful demos of one task (module docstring). Returns a summary dict."""
    from torchrl.collectors import Collector
    from tqdm import tqdm

    from flip_rl.envs.libero import make_libero_env
    from flip_rl.envs.libero_tasks import get_task
    from flip_rl.envs.replay import StateRenderer

    env_cfg = env_cfg or EnvConfig()
    collect_cfg = collect_cfg or CollectConfig()
    if expert_factory is None:
        from flip_rl.envs.experts import make_expert as expert_factory
    if episodes < 0:
        raise InputError(f"--episodes must be >= 0, got {episodes}")
    task = get_task(suite, task_id)
    out = Path(out)
    demo_path = out / f"{task.name}_demo.hdf5"
    fail_path = out / "failures" / f"{task.name}_failures.hdf5"
    have = _num_demos(demo_path)
    need = max(0, episodes - have)
    summary = {
        "task": task.name,
        "file": str(demo_path),
        "had": have,
        "added": 0,
        "failures": 0,
        "attempts": 0,
    }
    if need == 0:
        return summary
    used = _used_init_states(demo_path) | _used_init_states(fail_path)
    from flip_rl.envs.libero_tasks import init_states

    n_states = len(init_states(suite, task_id))
    candidates = [i for i in range(int(init_state_offset), n_states) if i not in used]
    candidates = candidates[: max(need, need * int(collect_cfg.max_attempts_factor))]
    if not candidates:
        raise InputError(
            f"{task.name}: no unused init states left from offset {init_state_offset} "
            f"({n_states} in all, {len(used)} used); use another --init-state-offset"
        )

    expert = expert_factory(suite, task_id)
    env = make_libero_env(
        suite,
        task_id,
        image_size=image_size,
        views=(),
        settle_steps=env_cfg.settle_steps,
        max_episode_steps=collect_cfg.max_steps,
        env_kwargs=env_kwargs,
    )
    env.set_init_state_sequence(candidates)
    policy = ExpertPolicy(env, expert)
    env.truncate_when = lambda: policy.steps_since_finished > collect_cfg.steps_after_finished
    renderer = StateRenderer(suite, task_id, image_size=image_size, views=views, antialias=env_cfg.antialias)
    header = libero_header(
        bddl_file=task.bddl_file,
        language=task.language,
        problem_name=env.raw_env.problem_name,
        domain_name=env.raw_env.domain_name,
        image_size=image_size,
        views=views,
    )
    model_file = env.raw_env.env.model.get_xml()
    collector = Collector(
        env,
        policy,
        frames_per_batch=collect_cfg.frames_per_batch,
        total_frames=-1,
        trajs_per_batch=1,
        traj_format="cat",
        auto_register_policy_transforms=False,
    )
    policy.armed = True
    bar = tqdm(
        total=need, desc=f"collect {task.name[:40]}", unit="demo", disable=not progress, position=position
    )
    try:
        for traj in collector:
            summary["attempts"] += 1
            init_id = int(traj.get("init_state_id")[0].item())
            rows = _rows_from_trajectory(traj)
            success = bool(rows.get(SUCCESS)[-1])
            frames = renderer.render_rgb(rows.get(SIM_STATE).numpy())  # T×V×H×W×3 upright
            rows.set(PIXELS, torch.from_numpy(frames).permute(0, 1, 4, 2, 3).contiguous())
            attrs = {"init_state_id": init_id, "expert": type(expert).__name__, "success": success}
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
        env.close()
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
    """Collect demos for several tasks; returns the demo files (``<out>/<task>_demo.hdf5``).

    ``workers > 1`` collects up to that many tasks at once, one process (and LIBERO env) per task.
    """
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    kwargs = dict(
        image_size=image_size,
        views=list(views),
        init_state_offset=init_state_offset,
        env_cfg=env_cfg,
        collect_cfg=collect_cfg,
        expert_factory=expert_factory,
        env_kwargs=env_kwargs,
        progress=progress,
    )
    tasks = [int(t) for t in tasks]
    if workers > 1 and len(tasks) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn: a forked child would inherit the parent's GL/MuJoCo state
        with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=mp.get_context("spawn")) as pool:
            futures = [
                pool.submit(collect_task, suite, t, episodes, out, position=i, **kwargs)
                for i, t in enumerate(tasks)
            ]
            summaries = [f.result() for f in futures]
    else:
        if workers > 1:
            log("note: --workers > 1 parallelises over tasks; one task is collected in one process")
        summaries = (collect_task(suite, t, episodes, out, **kwargs) for t in tasks)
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
    """``flip-rl collect --suite S --task I [J ...] --episodes N --image-size P --views ... --out DIR``."""
    if args.image_size <= 0:
        raise InputError(f"--image-size must be positive, got {args.image_size}")
    files = collect_demos(
        args.suite,
        args.task,
        args.episodes,
        args.image_size,
        args.views,
        args.out,
        init_state_offset=args.init_state_offset,
        workers=args.workers,
    )
    complete = all(_num_demos(f) >= args.episodes for f in files)
    return 0 if complete else 1
