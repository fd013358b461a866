import dataclasses
import json

import pytest
import torch
from agents.agent_fakes import DIMS, CountingEnv
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from flip_rl.agents.agent import ActingAgent
from flip_rl.config import load_config
from flip_rl.data.language import make_language_encoder
from flip_rl.data.schema import ACTION, ACTION_MASK, FLOW_POINTS, FLOW_VISIBLE, PIXELS, SUCCESS, grid_points
from flip_rl.data.store import ClipStore
from flip_rl.errors import InputError
from flip_rl.rollouts.finetune import finetune, rollout_rows
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers.checkpoint import read_meta
from flip_rl.trainers.policy import load_policy, train

torch.set_num_threads(1)
SHAPE = {"history": DIMS.history, "future": DIMS.plan_horizon, "action_horizon": DIMS.action_horizon}


def _cfg():
    overrides = [
        "policy.variant=dp",
        "policy.hidden=16",
        "policy.depth=1",
        "policy.heads=2",
        "policy.image_tokens=1",
        "policy.random_shift=0",
        "policy.inference_steps=2",
        "policy.eval_batches=1",
        "policy.train.steps=3",
        "policy.train.batch_size=4",
        "policy.train.logger=''",
        f"annotate.horizon={DIMS.plan_horizon}",
        f"data.history={DIMS.history}",
        "env.tasks=[0]",
        "eval.episodes_per_task=2",
    ]
    return load_config("tiny", overrides)


def static_tracks(rows: TensorDict, task_id: int) -> TensorDict:
    """A stand-in annotator: every grid point stays where it is."""
    t, d = rows.shape[0], DIMS
    grid = grid_points(int(d.num_points**0.5), d.image_size, d.image_size)
    rows[FLOW_POINTS] = grid.expand(t, d.views, d.plan_horizon, d.num_points, 2).clone()
    rows[FLOW_VISIBLE] = torch.ones(t, d.views, d.plan_horizon, d.num_points, dtype=torch.bool)
    return rows


@pytest.fixture
def setup(tmp_path):
    d = DIMS
    write_synthetic_store(
        tmp_path / "store",
        views=d.views,
        image_size=d.image_size,
        grid=int(d.num_points**0.5),
        horizon=d.plan_horizon,
        proprio_dim=d.proprio_dim,
        language_encoder=f"hash:{d.embedding_dim}",
        length=12,
    )
    cfg = _cfg()
    train(cfg, str(tmp_path / "store"), str(tmp_path / "runs" / "policy"), progress=False)
    policy = load_policy(tmp_path / "runs" / "policy", cfg=cfg.policy)
    agent = ActingAgent(policy, None, n_action_steps=4, language_encoder=make_language_encoder("hash:8"))
    return cfg, tmp_path, agent


def _short_env(task_id: int) -> TransformedEnv:
    return TransformedEnv(CountingEnv(length=5), InitTracker())


def _round(cfg, tmp, agent, *, steps: int, annotate=static_tracks, make_env=_short_env) -> dict:
    """One fine-tuning round on the stand-in env and annotator of this module."""
    return finetune(
        cfg,
        str(tmp / "store"),
        tmp / "runs",
        1,
        finetune_steps=steps,
        agent=agent,
        make_env=make_env,
        annotate=annotate,
    )


def test_rollout_rows_label_actions_and_success():
    env = TransformedEnv(CountingEnv(length=20, success_at=5), InitTracker())
    traj = env.rollout(10, lambda td: td.set("action", torch.full((7,), 0.5)))
    rows = rollout_rows(traj)
    assert rows.shape == (5,) and rows[ACTION_MASK].all() and (rows[ACTION] == 0.5).all()
    assert rows[SUCCESS].tolist() == [False, False, False, False, True]
    assert rows[PIXELS][:, 0, 0, 0, 0].tolist() == [0, 1, 2, 3, 4]  # observation at t, not t + 1


def test_finetune_appends_rollouts_and_keeps_existing_rows(setup):
    cfg, tmp, agent = setup
    store = ClipStore.open(tmp / "store", **SHAPE)
    n_rows, n_eps = len(store), len(store.episode_ids())
    before = store.storage._storage[:n_rows].clone()

    def make_env(task_id):
        return TransformedEnv(CountingEnv(length=6, success_at=4), InitTracker())

    log = _round(cfg, tmp, agent, steps=2, make_env=make_env)
    after_store = ClipStore.open(tmp / "store", **SHAPE)
    assert len(after_store.episode_ids()) == n_eps + 2
    after = after_store.storage._storage[:n_rows]
    for key in before.keys(True, True):
        assert torch.equal(before[key], after[key]), key  # existing rows untouched
    new = after_store.episode(log["rounds"][0]["episodes_added"][0])
    assert new.shape == (4,) and new[ACTION_MASK].all()
    assert log["rounds"][0]["success_rate"] == 1.0
    assert log["rounds"][0]["trained"]["policy"] == pytest.approx(
        {"from_step": 3, "to_step": 5, "last_loss": log["rounds"][0]["trained"]["policy"]["last_loss"]}
    )
    assert read_meta(tmp / "runs" / "policy" / "ckpt")["step"] == 5
    saved = json.loads((tmp / "runs" / "finetune.json").read_text())
    assert [r["round"] for r in saved["rounds"]] == [0]

    # a second call continues with the next round
    log = _round(cfg, tmp, agent, steps=2, make_env=make_env)
    assert [r["round"] for r in log["rounds"]] == [0, 1]
    assert read_meta(tmp / "runs" / "policy" / "ckpt")["step"] == 7


def test_failed_round_keeps_committed_episodes(setup):
    cfg, tmp, agent = setup
    calls = []

    def flaky(rows, task_id):
        calls.append(task_id)
        if len(calls) == 2:
            raise RuntimeError("tracker crashed")
        return static_tracks(rows, task_id)

    n_eps = len(ClipStore.open(tmp / "store", **SHAPE).episode_ids())
    with pytest.raises(RuntimeError, match="tracker crashed"):
        _round(cfg, tmp, agent, steps=1, annotate=flaky)
    assert len(ClipStore.open(tmp / "store", **SHAPE).episode_ids()) == n_eps + 1  # the first one stays
    assert not (tmp / "runs" / "finetune.json").exists()  # the round is not logged as done

    # rerunning redoes round 0: the stored episode is reused, only the missing one is collected
    log = _round(cfg, tmp, agent, steps=1)
    store = ClipStore.open(tmp / "store", **SHAPE)
    assert len(store.episode_ids()) == n_eps + 2
    sources = [e["source"] for e in store.episodes[n_eps:]]
    assert sources == ["rollout/r0/libero_10/0/0", "rollout/r0/libero_10/0/1"]
    (round0,) = log["rounds"]
    assert round0["episodes_resumed"] == [n_eps] and round0["episodes_added"] == [n_eps + 1]
    assert round0["tasks"]["libero_10/0"]["episodes"] == 2


def test_finetune_continues_the_checkpointed_network_whatever_the_config(setup):
    cfg, tmp, agent = setup
    # the run was trained as dp, hidden 16; a config left at the defaults (fv, hidden 96) must not matter
    other = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, variant="fv", hidden=32, depth=2))
    log = _round(other, tmp, agent, steps=2)
    assert log["rounds"][0]["trained"]["policy"]["to_step"] == 5
    policy = load_policy(tmp / "runs" / "policy")
    assert policy.cfg.variant == "dp" and policy.cfg.hidden == 16


def test_finetune_needs_a_policy_run(tmp_path):
    with pytest.raises(InputError, match="policy"):
        finetune(_cfg(), str(tmp_path), tmp_path, 1)
