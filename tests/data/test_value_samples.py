"""LIV sub-trajectory sampler: layout, clip indices, goal = last frame, adjacency, successes only, shifts."""

from __future__ import annotations

import pytest
import torch

from flip_rl.config import ValueConfig
from flip_rl.data.toy_episodes import make_toy_store
from flip_rl.data.value_samples import (
    GOAL,
    PAIR,
    SAMPLE_EPISODE,
    SAMPLE_STEP,
    START,
    LIVSubtrajectorySampler,
    clip_indices,
    shift_frames,
)
from flip_rl.errors import InputError

pytestmark = pytest.mark.usefixtures("one_thread")


def test_clip_indices_end_at_the_step_and_pad_with_frame_zero():
    assert clip_indices(torch.tensor(5), 3).tolist() == [3, 4, 5]
    assert clip_indices(torch.tensor(1), 4).tolist() == [0, 0, 0, 1]
    assert clip_indices(torch.tensor([0, 2]), 2).tolist() == [[0, 0], [1, 2]]


def test_samples_are_start_goal_and_adjacent_states_of_one_successful_episode():
    store = make_toy_store(
        tasks=2, episodes_per_task=2, failures_per_task=1, length=10, image_size=16, views=2
    )
    cfg = ValueConfig(clip_length=3, view=1, aug_shift=0)
    sampler = LIVSubtrajectorySampler(store, "train", cfg)
    batch = sampler.sample(12)
    assert batch[START].shape == (12, 3, 3, 16, 16) and batch[START].dtype == torch.uint8
    assert batch[GOAL].shape == (12, 3, 3, 16, 16)
    assert batch[PAIR].shape == (12, 4, 3, 16, 16)
    assert batch["language_embedding"].shape == (12, 16)
    for k in range(12):
        eid, i = int(batch[SAMPLE_EPISODE][k]), int(batch[SAMPLE_STEP][k])
        pix = store.episode(eid)["obs", "pixels"][:, 1]
        n = pix.shape[0]
        assert 0 <= i <= n - 2
        assert torch.equal(batch[START][k], pix[[0, 0, 0]])
        assert torch.equal(batch[GOAL][k], pix[[n - 3, n - 2, n - 1]])
        assert torch.equal(batch[PAIR][k], pix[clip_indices(torch.tensor(i + 1), 4)])
        task = int(batch["task_index"][k])
        assert torch.equal(batch["language_embedding"][k], store.language_table[task])
    val = LIVSubtrajectorySampler(store, "val", cfg)
    assert set(val.episodes) == {e for e in store.episode_ids("val") if val.success[e]}
    assert len(val.episodes) < len(store.episode_ids("val"))  # the failures are never sampled


def test_random_start_lies_before_the_pair():
    store = make_toy_store(tasks=1, episodes_per_task=1, length=12, image_size=16)
    cfg = ValueConfig(clip_length=1, random_start=True, aug_shift=0)
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(64)
    pix = store.episode(0)["obs", "pixels"][:, 0]
    starts = [int((pix == batch[START][k, 0]).flatten(1).all(1).nonzero()[0]) for k in range(64)]
    assert len(set(starts)) > 1
    assert all(s <= int(i) for s, i in zip(starts, batch[SAMPLE_STEP], strict=True))


def test_one_shift_for_the_whole_subtrajectory():
    img = torch.arange(16.0).view(1, 4, 4)
    moved = shift_frames(img, 1, 0)
    assert torch.equal(moved[0, :, 1:], img[0, :, :-1]) and torch.equal(moved[0, :, 0], img[0, :, 0])
    store = make_toy_store(tasks=1, episodes_per_task=1, length=8, image_size=16)
    batch = LIVSubtrajectorySampler(store, "train", ValueConfig(clip_length=1, aug_shift=3), seed=1).sample(
        16
    )
    pix = store.episode(0)["obs", "pixels"][:, 0]
    n = pix.shape[0]
    for k in range(16):  # the goal's shift, found by search, also explains the start
        shifts = [
            (dx, dy)
            for dx in range(-3, 4)
            for dy in range(-3, 4)
            if torch.equal(shift_frames(pix[n - 1], dx, dy), batch[GOAL][k, 0])
        ]
        assert any(torch.equal(shift_frames(pix[0], dx, dy), batch[START][k, 0]) for dx, dy in shifts)


def test_a_split_without_successes_is_a_clear_error():
    store = make_toy_store(tasks=1, episodes_per_task=1, val_per_task=0, failures_per_task=1, image_size=16)
    with pytest.raises(InputError, match="no successful episode"):
        LIVSubtrajectorySampler(store, "val", ValueConfig())
    with pytest.raises(InputError, match="view"):
        LIVSubtrajectorySampler(store, "train", ValueConfig(view=2))


def test_step_stride_spaces_the_pair_k_frames_apart():
    store = make_toy_store(tasks=1, episodes_per_task=1, length=12, image_size=16)
    cfg = ValueConfig(clip_length=2, step_stride=3, aug_shift=0)
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(16)
    assert batch[PAIR].shape[1] == 5  # frames i-1 .. i+3
    pix = store.episode(0)["obs", "pixels"][:, 0]
    for k in range(16):
        i = int(batch[SAMPLE_STEP][k])
        assert i + 3 <= pix.shape[0] - 1
        assert torch.equal(batch[PAIR][k, :2], pix[clip_indices(torch.tensor(i), 2)])
        assert torch.equal(batch[PAIR][k, 3:], pix[clip_indices(torch.tensor(i + 3), 2)])
