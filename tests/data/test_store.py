"""The clip store: layout of samples, contiguous edge-padded clips, splits, reopening, appending, videos."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler

from flip_rl.data import schema as S
from flip_rl.data.language import HashingEncoder, make_language_encoder
from flip_rl.data.store import ClipStore, StoreError, make_clip_buffer
from flip_rl.testing.stores import synthetic_episode, write_synthetic_store


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> ClipStore:
    path = tmp_path_factory.mktemp("store") / "s"
    return write_synthetic_store(path, tasks=2, episodes_per_task=3, length=10, history=3, future=4)


def test_sample_layout(store: ClipStore) -> None:
    b = store.sample(8, generator=torch.Generator().manual_seed(0))
    h, f, ta = 3, 4, store.action_horizon
    assert b.batch_size == torch.Size([8])
    assert b[S.HISTORY_PIXELS].shape == (8, h, 1, 3, 32, 32) and b[S.HISTORY_PIXELS].dtype == torch.uint8
    assert b[S.FUTURE_PIXELS].shape == (8, f, 1, 3, 32, 32)
    assert b[S.HISTORY_PROPRIO].shape == (8, h, 9)
    assert b[S.FLOW_POINTS].shape == (8, 1, 4, 16, 2) and b[S.FLOW_VISIBLE].dtype == torch.bool
    assert b[S.LANGUAGE_EMBEDDING].shape == (8, 16)
    assert b[S.ACTION].shape == (8, ta, 7) and b[S.ACTION_MASK].shape == (8, ta)
    assert torch.equal(b[S.LANGUAGE_EMBEDDING], store.language_table[b[S.TASK_INDEX]])
    # the flow at t starts at the grid
    grid = S.grid_points(4, 32, 32)
    assert torch.allclose(b[S.FLOW_POINTS][:, :, 0], grid.expand(8, 1, 16, 2))


def test_clips_are_contiguous_steps_of_one_episode_padded_at_the_edges(store: ClipStore) -> None:
    rb = store.buffer("train", clips_per_batch=64)
    assert isinstance(rb, TensorDictReplayBuffer) and isinstance(rb.sampler, SliceSampler)
    clips = rb.sample().reshape(64, 7)
    ep, step = clips[S.EPISODE], clips[S.STEP]
    assert (ep == ep[:, :1]).all(), "a clip mixes episodes"
    lengths = {e["episode"]: e["length"] for e in store.episodes}
    t = step[:, 2]  # current frame: the last of h = 3 history frames
    expected = (t[:, None] + torch.arange(-2, 5)[None]).clamp(min=0)
    last = torch.tensor([lengths[int(e)] - 1 for e in ep[:, 0]])
    expected = torch.minimum(expected, last[:, None])
    assert torch.equal(step, expected)
    assert (t < 2).any() and (t > last - 4).any(), "edges were not sampled; test too weak"
    # padded frames are copies of the first / last frame
    for i in range(64):
        if int(t[i]) == 0:
            px = clips[S.PIXELS][i]
            assert torch.equal(px[0], px[2]) and torch.equal(px[1], px[2])


def test_sample_padding_and_masks(store: ClipStore) -> None:
    g = torch.Generator().manual_seed(1)
    b = store.sample(256, generator=g)
    lengths = {e["episode"]: e["length"] for e in store.episodes}
    for i in range(256):
        t, e = int(b[S.STEP][i]), int(b[S.EPISODE][i])
        ep = store.episode(e)
        hist = [max(t - 2 + j, 0) for j in range(3)]
        assert torch.equal(b[S.HISTORY_PIXELS][i], ep[S.PIXELS][hist])
        fut = [min(t + 1 + j, lengths[e] - 1) for j in range(4)]
        assert torch.equal(b[S.FUTURE_PIXELS][i], ep[S.PIXELS][fut])
        assert torch.equal(b[("history", "valid")][i], torch.tensor([t - 2 + j >= 0 for j in range(3)]))
        n_act = min(store.action_horizon, lengths[e] - t)
        assert b[S.ACTION_MASK][i, :n_act].all() and not b[S.ACTION_MASK][i, n_act:].any()
        assert torch.equal(b[S.FLOW_POINTS][i], ep[S.FLOW_POINTS][t])


def test_splits_hold_out_episodes_per_task(store: ClipStore) -> None:
    val, train = store.episode_ids("val"), store.episode_ids("train")
    assert len(val) == 2 and not set(val) & set(train)
    assert sorted({store.episodes[e]["task_index"] for e in val}) == [0, 1]
    for split, ids in (("val", val), ("train", train)):
        b = store.sample(64, split=split, generator=torch.Generator().manual_seed(2))
        assert set(b[S.EPISODE].tolist()) <= set(ids)


def test_reopen_is_instant_and_append_only(tmp_path) -> None:
    path = tmp_path / "s"
    write_synthetic_store(path, tasks=1, episodes_per_task=2, length=8)
    store = ClipStore.open(path, history=2, future=3, action_horizon=2)
    n, before = len(store), store.episode(1)
    rows = synthetic_episode(600, generator=torch.Generator().manual_seed(5))  # forces the storage to grow
    eid = store.add_episode(rows, language="a brand new task", success=False)
    assert eid == 2 and len(store) == n + 600 and len(store.tasks) == 2
    again = ClipStore.open(path)
    assert len(again) == n + 600 and again.episodes[2]["split"] == "val"  # first episode of the new task
    assert (again.episode(1) == before).all()
    assert torch.equal(again.episode(2)[S.PIXELS], rows[S.PIXELS])
    assert again.language_table.shape == (2, 16)
    assert not again.episode(2)[S.SUCCESS].any()


def test_action_free_video_episode(tmp_path) -> None:
    store = write_synthetic_store(tmp_path / "s", tasks=1, episodes_per_task=1, length=6, with_actions=False)
    b = store.sample(16, split="val")
    assert not b[S.ACTION_MASK].any()
    assert not store.episodes[0]["has_action"]


def test_bad_rows_are_rejected(tmp_path) -> None:
    store = write_synthetic_store(tmp_path / "s", tasks=1, episodes_per_task=1, length=6)
    rows = synthetic_episode(5, image_size=16)
    with pytest.raises(StoreError, match="obs"):
        store.add_episode(rows, language="x")
    with pytest.raises(StoreError, match="language"):
        store.add_episode(synthetic_episode(5))
    with pytest.raises(StoreError, match="lack"):
        store.add_episode(
            TensorDict({S.PIXELS: torch.zeros(3, 1, 3, 32, 32, dtype=torch.uint8)}, [3]), language="x"
        )
    with pytest.raises(StoreError, match="not a clip store"):
        ClipStore.open(tmp_path / "nothing")
    with pytest.raises(StoreError, match="already"):
        ClipStore.create(tmp_path / "s", image_size=32, views=["a"], grid=4, horizon=4)
    with pytest.raises(StoreError, match="grid"):
        ClipStore.open_or_create(tmp_path / "s", image_size=32, views=["view0"], grid=5, horizon=4)


def test_make_clip_buffer(store: ClipStore) -> None:
    rb = make_clip_buffer(store.path, history=2, future=2, split="val", clips_per_batch=5)
    out = rb.sample()
    assert out.shape == (20,)
    assert set(out[S.EPISODE].tolist()) <= set(store.episode_ids("val"))
    with pytest.raises(StoreError, match=r"ClipStore.*add_episode"):
        rb.extend(out)
    with pytest.raises(StoreError, match=r"add_episode"):
        rb.add(out[0])
    assert len(ClipStore.open(store.path)) == len(store)  # nothing was written


def test_make_clip_buffer_samples_a_default_batch(store: ClipStore) -> None:
    rb = make_clip_buffer(store.path, history=2, future=2)
    out = rb.sample()
    assert out.shape == (32 * 4,)
    clips = out.reshape(32, 4)
    assert (clips[S.EPISODE] == clips[S.EPISODE][:, :1]).all()


def test_hashing_encoder_is_deterministic_and_swappable() -> None:
    enc = make_language_encoder("hash:32")
    a, b = enc.encode(["open the drawer", "close the drawer"]), HashingEncoder(32).encode(["open the drawer"])
    assert a.shape == (2, 32) and torch.allclose(a[0], b[0])
    assert not torch.allclose(a[0], a[1]) and torch.allclose(a.norm(dim=-1), torch.ones(2))


def test_store_is_exported_from_the_data_package() -> None:
    import flip_rl.data

    assert flip_rl.data.make_clip_buffer is make_clip_buffer and flip_rl.data.ClipStore is ClipStore


@pytest.mark.slow
def test_packaged_minilm_encoder_runs_offline() -> None:
    enc = make_language_encoder("minilm")
    e = enc.encode(["put both the alphabet soup and the tomato sauce in the basket", "turn on the stove"])
    assert e.shape == (2, 384) and enc.dim == 384
    assert torch.allclose(e.norm(dim=-1), torch.ones(2), atol=1e-4) and float(e[0] @ e[1]) < 0.9
