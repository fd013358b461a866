"""Does the policy reproduce its demos? Open-loop chunk errors along whole demos, and closed loop from a
demo's initial state step by step against the demo's recorded states.

    samples = demo_model_samples(store, episode_id)            # one model sample per frame of the demo
    errors = open_loop_errors(policy, store, [episode_id])      # chunk vs the demo's own actions, per frame
    agree = between_demo_agreement(policy, store, ids)          # does it act on what differs between demos?
    track = follow_demo(policy, store, episode_id, env)         # act from the demo's init state; where it leaves

``open_loop_errors`` feeds the policy the demo's own observations at every frame t and compares the first
``n_action_steps`` actions of its chunk with the demo's actions t .. t+n-1 (the ones the agent would execute):
mean squared error in normalised units per action dimension, and the agreement of the gripper's command
(-1 open, 0 hold, +1 close, the expert's three levels) after rounding. Over training demos it says whether
the policy fits at all; at the levels measured on LIBERO task 5 it did not predict closed-loop success.

``between_demo_agreement`` asks whether the policy acts on what differs between demos: at a few frame
indices, its actions across demos against theirs (spread, RMSE, correlation per dimension). The scene
differences that set a demo's first actions (where the object lies) are a few pixels; a policy that has
not learnt to see them predicts the average action there, which the whole-demo error hardly shows.

``follow_demo`` runs the :class:`~flip_rl.agents.agent.ActingAgent` from the LIBERO init state the demo
started from and records, per step, the distance of the end effector (proprio ``ee_pos``, m) from the demo's
at the same step, and the step where it first exceeds ``tolerance``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import h5py
import numpy as np
import torch
from tensordict import TensorDict

from flip_rl.agents.agent import ActingAgent
from flip_rl.data.clips import clip_offsets, clip_rows
from flip_rl.data.schema import (
    ACTION,
    ACTION_MASK,
    FLOW_POINTS,
    FLOW_VISIBLE,
    FUTURE_PIXELS,
    HISTORY_PIXELS,
    HISTORY_PROPRIO,
    LANGUAGE_EMBEDDING,
    PIXELS,
    PROPRIO,
    TASK_INDEX,
)
from flip_rl.errors import InputError

EE_POS = slice(9, 12)  # proprio layout of flip_rl.envs.observations: robot0_eef_pos (m)
GRIPPER = 6  # action dimension of the gripper command


def demo_model_samples(store: Any, episode_id: int) -> TensorDict:
    """The model sample (layout of :mod:`flip_rl.data.schema`) of every frame t of one stored episode: T rows,
    built with the clip store's own clamping (history padded with the first frame, future with the last,
    actions past the end masked)."""
    info = store.episodes[int(episode_id)]
    rows = store.episode(int(episode_id))
    t_len = rows.shape[0]
    current = torch.arange(t_len)
    start, stop = torch.zeros(t_len, dtype=torch.long), torch.full((t_len,), t_len - 1)
    h, f, ta = store.history, store.future, store.action_horizon
    clip = clip_rows(current, start, stop, clip_offsets(h, f))
    act = clip_rows(current, start, stop, torch.arange(ta))
    pixels = rows.get(PIXELS)[clip]
    out = {
        HISTORY_PIXELS: pixels[:, :h],
        HISTORY_PROPRIO: rows.get(PROPRIO)[clip[:, :h]],
        FUTURE_PIXELS: pixels[:, h:],
        LANGUAGE_EMBEDDING: store.language_table[info["task_index"]].expand(t_len, -1),
        TASK_INDEX: torch.full((t_len,), int(info["task_index"])),
    }
    keys = rows.keys(True)
    if FLOW_POINTS in keys:
        out[FLOW_POINTS] = rows.get(FLOW_POINTS)
        out[FLOW_VISIBLE] = rows.get(FLOW_VISIBLE)
    if ACTION in keys:
        in_episode = (current[:, None] + torch.arange(ta)[None]) <= stop[:, None]
        out[ACTION] = rows.get(ACTION)[act]
        out[ACTION_MASK] = rows.get(ACTION_MASK)[act] & in_episode
    return TensorDict(out, batch_size=[t_len])


def _gripper_level(x: torch.Tensor) -> torch.Tensor:
    """Gripper commands → -1 / 0 / +1 (the scripted experts' levels), thresholds at ±0.5."""
    return torch.where(x > 0.5, 1, torch.where(x < -0.5, -1, 0))


@torch.no_grad()
def open_loop_errors(
    policy: Any,
    store: Any,
    episode_ids: Sequence[int],
    *,
    n_action_steps: int | None = None,
    batch_size: int = 64,
    seed: int = 0,
) -> dict[str, Any]:
    """Chunk errors of ``policy`` fed each demo's own observations at every frame (module docstring).

    Returns ``mse`` (normalised units, mean over frames and executed steps), ``mse_per_dim`` (7),
    ``gripper_agreement`` (fraction of executed steps whose rounded gripper command matches the demo's),
    ``per_episode`` (the same per demo, with ``mse_per_frame``), and ``frames``.
    """
    n = int(policy.cfg.n_action_steps if n_action_steps is None else n_action_steps)
    if not 1 <= n <= policy.dims.action_horizon:
        raise InputError(f"n_action_steps={n}; expected 1..{policy.dims.action_horizon}")
    if not episode_ids:
        raise InputError("open_loop_errors: no episodes given")
    policy.eval()
    device = next(policy.parameters()).device
    g = torch.Generator().manual_seed(seed)
    se_dim = torch.zeros(policy.dims.action_dim)
    count = agree = 0.0
    frames = 0
    per_episode = []
    for eid in episode_ids:
        samples = demo_model_samples(store, eid)
        frames += samples.shape[0]
        if ACTION not in samples.keys():
            raise InputError(f"episode {eid} has no actions to compare with")
        frame_mse = []
        ep_se, ep_count, ep_agree = torch.zeros_like(se_dim), 0.0, 0.0
        for i in range(0, samples.shape[0], batch_size):
            batch = samples[i : i + batch_size].to(device)
            pred = policy.sample(batch, generator=g).cpu()[:, :n]
            true = batch.get(ACTION)[:, :n].float().cpu()
            mask = batch.get(ACTION_MASK)[:, :n].float().cpu()
            err = (policy.normalizer.normalize(pred) - policy.normalizer.normalize(true)) ** 2  # B×n×A
            ep_se += (err * mask[..., None]).sum((0, 1))
            frame_mse.append((err.mean(-1) * mask).sum(1) / mask.sum(1).clamp_min(1))
            same = (_gripper_level(pred[..., GRIPPER]) == _gripper_level(true[..., GRIPPER])).float()
            ep_agree += float((same * mask).sum())
            ep_count += float(mask.sum())
        se_dim += ep_se
        count += ep_count
        agree += ep_agree
        per_episode.append(
            {
                "episode": int(eid),
                "mse": float(ep_se.sum() / max(ep_count, 1.0) / len(ep_se)),
                "gripper_agreement": ep_agree / max(ep_count, 1.0),
                "mse_per_frame": torch.cat(frame_mse).tolist(),
            }
        )
    per_dim = se_dim / max(count, 1.0)
    return {
        "mse": float(per_dim.mean()),
        "mse_per_dim": per_dim.tolist(),
        "gripper_agreement": agree / max(count, 1.0),
        "frames": frames,
        "per_episode": per_episode,
    }


@torch.no_grad()
def between_demo_agreement(
    policy: Any,
    store: Any,
    episode_ids: Sequence[int],
    frames: Sequence[int] = (0, 20, 40),
    *,
    n_action_steps: int | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Does the policy respond to what differs between demos, or act the average demo?

    At each frame index f of every demo (fed the demo's own observations), the mean of the first
    ``n_action_steps`` actions of the policy's chunk against the demo's, across demos. Per frame and action
    dimension (raw action units): ``spread`` (the demos' standard deviation), ``rmse`` (the policy's) and
    ``correlation`` (Pearson; NaN where the demos or the policy's actions do not vary). A policy blind to the scene's differences
    (where the object is) has correlation near 0 and RMSE near the spread even on its training demos.
    """
    n = int(policy.cfg.n_action_steps if n_action_steps is None else n_action_steps)
    if not 1 <= n <= policy.dims.action_horizon:
        raise InputError(f"n_action_steps={n}; expected 1..{policy.dims.action_horizon}")
    if len(episode_ids) < 3:
        raise InputError(f"between_demo_agreement: {len(episode_ids)} episodes given; expected at least 3")
    policy.eval()
    device = next(policy.parameters()).device
    g = torch.Generator().manual_seed(seed)
    pred: dict[int, list[torch.Tensor]] = {int(f): [] for f in frames}
    true: dict[int, list[torch.Tensor]] = {int(f): [] for f in frames}
    for eid in episode_ids:
        samples = demo_model_samples(store, eid)
        if ACTION not in samples.keys():
            raise InputError(f"episode {eid} has no actions to compare with")
        at = [f for f in pred if f < samples.shape[0]]
        if not at:
            continue
        batch = samples[torch.tensor(at)].to(device)
        chunk = policy.sample(batch, generator=g).cpu()[:, :n]
        mask = batch.get(ACTION_MASK)[:, :n].float().cpu()[..., None]
        demo = batch.get(ACTION)[:, :n].float().cpu()
        for i, f in enumerate(at):
            w = mask[i].sum().clamp_min(1)
            pred[f].append((chunk[i] * mask[i]).sum(0) / w)
            true[f].append((demo[i] * mask[i]).sum(0) / w)
    out: dict[str, Any] = {"episodes": len(episode_ids), "frames": {}}
    for f in pred:
        if len(pred[f]) < 3:
            continue
        p, t = torch.stack(pred[f]).double(), torch.stack(true[f]).double()
        pc, tc = p - p.mean(0), t - t.mean(0)
        denom = (pc.square().sum(0) * tc.square().sum(0)).sqrt()
        varies = (p.std(0, unbiased=False) > 1e-6) & (t.std(0, unbiased=False) > 1e-6)  # both sides move
        corr = torch.where(varies, (pc * tc).sum(0) / denom.clamp_min(1e-30), torch.nan)
        out["frames"][f] = {
            "demos": p.shape[0],
            "spread": t.std(0, unbiased=False).tolist(),
            "rmse": (p - t).square().mean(0).sqrt().tolist(),
            "correlation": corr.tolist(),
        }
    return out


def demo_init_state_id(store: Any, episode_id: int) -> int:
    """The LIBERO init state a stored demo started from (recorded by collection in its HDF5 attrs): a fixed
    id 0 .. n-1, or a random placement's id (>= ``flip_rl.envs.libero.RANDOM_PLACEMENT_BASE``)."""
    info = store.episodes[int(episode_id)]
    file, demo = info.get("file"), info.get("demo")
    if not file or not demo:
        raise InputError(f"episode {episode_id} records no source demo file; cannot find its init state")
    with h5py.File(file, "r") as f:
        value = f["data"][demo].attrs.get("init_state_id")
    if value is None or int(value) < 0:
        raise InputError(f"{file}:{demo} has no init_state_id (not collected from a fixed LIBERO init state)")
    return int(value)


@torch.no_grad()
def follow_demo(
    policy: Any,
    store: Any,
    episode_id: int,
    env: Any,
    *,
    language_encoder: Any = None,
    tolerance: float = 0.02,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Closed loop from a demo's init state: per step, the end effector's distance (m) from the demo's.

    ``env`` is a LIBERO env of the demo's task (``make_libero_env``, same views and image size as the store)
    with an ``InitTracker`` (``make_agent_env`` builds one); it is reset to the demo's init state.
    Returns ``ee_distance`` (per step), ``departure_step`` (first step over ``tolerance``, or None),
    ``success`` and ``length``.
    """
    info = store.episodes[int(episode_id)]
    rows = store.episode(int(episode_id))
    demo_ee = rows.get(PROPRIO)[:, EE_POS].double()
    emb = None if language_encoder is not None else store.language_table[info["task_index"]]
    agent = ActingAgent(policy, language_encoder=language_encoder, language_embedding=emb)
    base = env.base_env if hasattr(env, "base_env") else env
    base.set_init_state_id(demo_init_state_id(store, episode_id))
    steps = int(max_steps or 2 * rows.shape[0])
    td = env.reset()
    distances: list[float] = []
    success = False
    for t in range(steps):
        ee = td.get(PROPRIO)[EE_POS].double()
        ref = demo_ee[min(t, demo_ee.shape[0] - 1)]
        distances.append(float((ee - ref).norm()))
        td = env.step(agent(td))
        success = bool(td.get(("next", "success")).any())
        td = td.get("next")
        if success or bool(td.get("done").any()):
            break
    over = [i for i, d in enumerate(distances) if d > tolerance]
    return {
        "episode": int(episode_id),
        "ee_distance": distances,
        "departure_step": over[0] if over else None,
        "max_distance": float(np.max(distances)) if distances else 0.0,
        "success": success,
        "length": len(distances),
        "demo_length": int(rows.shape[0]),
    }
