"""flip_rl.testing: each helper builds what its docstring says (the tests elsewhere only use them)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from flip_rl.config import FlipConfig, load_config
from flip_rl.data import schema as S
from flip_rl.data.store import ClipStore
from flip_rl.envs.observations import PROPRIO_DIM
from flip_rl.testing.agents import random_dp_agent
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.testing.stores import synthetic_episode, write_synthetic_store
from flip_rl.testing.toy_episodes import make_toy_store
from flip_rl.testing.world_models import random_world_model


def test_synthetic_sample_has_the_model_sample_layout():
    td = make_synthetic_sample(3, history=2, horizon=4, future=5, views=2, image_size=32, grid=4)
    shapes = {
        S.HISTORY_PIXELS: (3, 2, 2, 3, 32, 32),
        S.HISTORY_PROPRIO: (3, 2, 9),
        S.FUTURE_PIXELS: (3, 5, 2, 3, 32, 32),
        S.FLOW_POINTS: (3, 2, 4, 16, 2),
        S.FLOW_VISIBLE: (3, 2, 4, 16),
        S.LANGUAGE_EMBEDDING: (3, 16),
        S.ACTION: (3, 4, S.ACTION_DIM),
        S.ACTION_MASK: (3, 4),
        S.TASK_INDEX: (3,),
    }
    assert {k: tuple(td.get(k).shape) for k in shapes} == shapes
    assert td.get(S.HISTORY_PIXELS).dtype == torch.uint8 and td.get(S.ACTION_MASK).all()
    points = td.get(S.FLOW_POINTS)
    moving = (points[:, :, -1] != points[:, :, 0]).any(-1)  # B×V×K: the grid points on the square
    assert moving.any() and not moving.all()  # the square's points move, the background's stay
    assert torch.allclose(points[:, :, 0], S.grid_points(4, 32, 32).expand(3, 2, 16, 2))
    same_task = td.get(S.TASK_INDEX)[:, None] == td.get(S.TASK_INDEX)[None]
    emb = td.get(S.LANGUAGE_EMBEDDING)
    assert torch.equal(torch.cdist(emb, emb) < 1e-6, same_task)  # one embedding per task


def test_synthetic_episode_tracks_hold_still_past_the_last_frame():
    rows = synthetic_episode(6, image_size=16, grid=2, horizon=3, with_actions=False)
    assert rows.batch_size == torch.Size([6]) and S.ACTION not in rows.keys(True)
    points = rows.get(S.FLOW_POINTS)  # T×V×L×K×2
    assert points.shape == (6, 1, 3, 4, 2)
    assert torch.equal(points[-1, :, 1:], points[-1, :, :1].expand(1, 2, 4, 2))


def test_synthetic_store_opens_and_samples(tmp_path):
    write_synthetic_store(
        tmp_path / "s", tasks=2, episodes_per_task=2, length=6, image_size=16, grid=2, horizon=2
    )
    store = ClipStore.open(tmp_path / "s", history=2, future=2, action_horizon=3)
    assert [t["language_instruction"] for t in store.tasks] == ["synthetic task 0", "synthetic task 1"]
    assert len(store.episode_ids("train")) == 2 and len(store.episode_ids("val")) == 2
    assert all(6 <= store.episode(e).batch_size[0] <= 9 for e in store.episode_ids())
    batch = store.sample(3, split="train")
    assert batch.get(S.HISTORY_PIXELS).shape == (3, 2, 1, 3, 16, 16)
    assert batch.get(S.FLOW_POINTS).shape == (3, 1, 2, 4, 2) and batch.get(S.ACTION).shape == (3, 3, 7)


def test_toy_store_holds_train_val_and_failed_episodes():
    store = make_toy_store(tasks=2, episodes_per_task=2, val_per_task=1, failures_per_task=1, image_size=16)
    assert len(store.episode_ids("train")) == 4 and len(store.episode_ids("val")) == 4
    last_success = [bool(store.episode(e).get(S.SUCCESS)[-1]) for e in store.episode_ids("val")]
    assert sorted(last_success) == [False, False, True, True]
    ep = store.episode(0)
    assert ep.get(S.PIXELS).shape[1:] == (1, 3, 16, 16) and ep.get(S.PIXELS).dtype == torch.uint8
    assert store.language_table.shape == (2, 16) and store.meta["embedding_dim"] == 16


def _tiny() -> FlipConfig:
    cfg = FlipConfig()
    cfg.action.hidden, cfg.action.enc_layers, cfg.action.dec_layers = 32, 1, 1
    cfg.dynamics.hidden, cfg.dynamics.depth = 32, 2
    cfg.autoencoder.block_out_channels, cfg.autoencoder.norm_num_groups = [8, 8], 4
    cfg.value.conv_channels, cfg.value.frame_dim, cfg.value.embed_dim = [8, 8], 16, 16
    cfg.value.language_hidden = 32
    cfg.planner.num_inference_steps = 2
    return cfg


def test_random_world_model_plans_one_step():
    from flip_rl.planners.beam_search import BeamSearchPlanner
    from flip_rl.planners.factory import WorldShapes, make_world_model_env

    torch.set_num_threads(1)
    shapes = WorldShapes(history=2, views=1, image_size=16, horizon=3, num_points=4, embedding_dim=16)
    cfg = _tiny()
    wm = random_world_model(shapes, cfg)
    assert not (wm.action.training or wm.dynamics.training or wm.value.training)
    start = make_synthetic_sample(1, history=2, horizon=3, image_size=16, grid=2)[0]
    env = make_world_model_env(wm, shapes, start=start.select(S.HISTORY_PIXELS, S.LANGUAGE_EMBEDDING))
    plan = BeamSearchPlanner(env, cfg.planner)(env.reset())
    assert plan["plan", "flow"].shape == (1, 3, 4, 2)  # V×L×K×2


def test_random_dp_agent_acts():
    torch.set_num_threads(1)
    cfg = load_config("tiny", ["env.image_size=32"])
    agent = random_dp_agent(cfg, embedding_dim=16)
    views = len(cfg.env.views)
    obs = {S.PIXELS: torch.zeros(views, 3, 32, 32, dtype=torch.uint8), S.PROPRIO: torch.zeros(PROPRIO_DIM)}
    out = agent(TensorDict(obs, batch_size=[]))
    assert out.get("action").shape == (S.ACTION_DIM,) and torch.isfinite(out.get("action")).all()
