"""LIV sub-trajectory sampler: layout, clip indices, goal = last frame, next-segment and one-step pairs, random
starts, successes only, shifts."""

from __future__ import annotations

import pytest
import torch

from flip_rl.config import ValueConfig
from flip_rl.data.value_samples import (
    GOAL,
    PAIR,
    SAMPLE_EPISODE,
    SAMPLE_START,
    SAMPLE_STEP,
    START,
    LIVSubtrajectorySampler,
    clip_indices,
    pair_offset,
    shift_frames,
)
from flip_rl.errors import InputError
from flip_rl.testing.toy_episodes import make_toy_store

pytestmark = pytest.mark.usefixtures("one_thread")


def test_clip_indices_end_at_the_step_and_pad_with_frame_zero():
    assert clip_indices(torch.tensor(5), 3).tolist() == [3, 4, 5]
    assert clip_indices(torch.tensor(1), 4).tolist() == [0, 0, 0, 1]
    assert clip_indices(torch.tensor([0, 2]), 2).tolist() == [[0, 0], [1, 2]]


def test_one_step_samples_are_start_goal_and_adjacent_states_of_one_successful_episode():
    store = make_toy_store(
        tasks=2, episodes_per_task=2, failures_per_task=1, length=10, image_size=16, views=2
    )
    cfg = ValueConfig(clip_length=3, view=1, aug_shift=0, pairing="one_step", random_start=False)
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
        start = pix[int(batch[SAMPLE_START][k])]
        assert any(torch.equal(shift_frames(start, dx, dy), batch[START][k, 0]) for dx, dy in shifts)


def test_a_split_without_successes_is_a_clear_error():
    store = make_toy_store(tasks=1, episodes_per_task=1, val_per_task=0, failures_per_task=1, image_size=16)
    with pytest.raises(InputError, match="no successful episode"):
        LIVSubtrajectorySampler(store, "val", ValueConfig())
    with pytest.raises(InputError, match="view"):
        LIVSubtrajectorySampler(store, "train", ValueConfig(view=2))


def test_step_stride_spaces_the_pair_k_frames_apart():
    store = make_toy_store(tasks=1, episodes_per_task=1, length=12, image_size=16)
    cfg = ValueConfig(clip_length=2, step_stride=3, aug_shift=0, pairing="one_step")
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(64)  # random starts: none past the pair
    assert batch[PAIR].shape[1] == 5  # frames i-1 .. i+3
    pix = store.episode(0)["obs", "pixels"][:, 0]
    for k in range(64):
        i = int(batch[SAMPLE_STEP][k])
        assert int(batch[SAMPLE_START][k]) <= i and i + 3 <= pix.shape[0] - 1
        assert torch.equal(batch[PAIR][k, :2], pix[clip_indices(torch.tensor(i), 2)])
        assert torch.equal(batch[PAIR][k, 3:], pix[clip_indices(torch.tensor(i + 3), 2)])


def test_next_segment_pairs_a_clip_with_the_clip_right_after_it():
    store = make_toy_store(tasks=2, episodes_per_task=2, length=14, image_size=16)
    cfg = ValueConfig(clip_length=4, aug_shift=0)
    assert cfg.pairing == "next_segment" and pair_offset(cfg) == 4
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(48)
    assert batch[PAIR].shape[1] == 8
    for k in range(48):
        eid, i = int(batch[SAMPLE_EPISODE][k]), int(batch[SAMPLE_STEP][k])
        pix = store.episode(eid)["obs", "pixels"][:, 0]
        n = pix.shape[0]
        assert 3 <= i and i + 4 <= n - 1  # both clips lie inside the episode (no padded frame)
        assert torch.equal(batch[PAIR][k, :4], pix[i - 3 : i + 1])  # s_i: frames i-3 .. i
        assert torch.equal(batch[PAIR][k, 4:], pix[i + 1 : i + 5])  # s_i+1 starts where s_i ends
        assert torch.equal(batch[GOAL][k], pix[n - 4 :])
    assert len(set(batch[SAMPLE_STEP].tolist())) > 3


def test_next_segment_starts_are_random_whole_clips_up_to_the_pair():
    store = make_toy_store(tasks=1, episodes_per_task=2, length=16, image_size=16)
    cfg = ValueConfig(clip_length=3, aug_shift=0)
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(64)
    starts, steps = batch[SAMPLE_START].tolist(), batch[SAMPLE_STEP].tolist()
    assert len(set(starts)) > 3 and min(starts) >= 2  # not always the first step, never a padded clip
    assert all(s <= i for s, i in zip(starts, steps, strict=True))
    for k in range(64):
        pix = store.episode(int(batch[SAMPLE_EPISODE][k]))["obs", "pixels"][:, 0]
        assert torch.equal(batch[START][k], pix[clip_indices(torch.tensor(starts[k]), 3)])
    fixed = LIVSubtrajectorySampler(store, "train", ValueConfig(clip_length=3, random_start=False)).sample(8)
    assert fixed[SAMPLE_START].tolist() == [0] * 8


def test_next_segment_in_an_episode_shorter_than_two_clips_stays_inside_it():
    store = make_toy_store(tasks=1, episodes_per_task=1, length=4, image_size=16)
    cfg = ValueConfig(clip_length=4, aug_shift=0)
    batch = LIVSubtrajectorySampler(store, "train", cfg).sample(4)
    pix = store.episode(0)["obs", "pixels"][:, 0]
    n = pix.shape[0]
    assert n < 8 and batch[SAMPLE_STEP].tolist() == [0] * 4
    assert torch.equal(batch[PAIR][0], pix[clip_indices(torch.tensor(4), 8).clamp(max=n - 1)])


def test_one_step_ablation_draws_the_pairs_of_the_earlier_sampler():
    """pairing=one_step with random_start=false: the same generator draws, hence the same samples."""
    store = make_toy_store(tasks=2, episodes_per_task=2, length=10, image_size=16)
    cfg = ValueConfig(clip_length=2, step_stride=2, aug_shift=0, pairing="one_step", random_start=False)
    sampler = LIVSubtrajectorySampler(store, "train", cfg, seed=5)
    batch = sampler.sample(16)
    g = torch.Generator().manual_seed(5)
    pick = torch.randint(len(sampler.episodes), (16,), generator=g)
    for k, e in enumerate(pick.tolist()):
        eid = sampler.episodes[e]
        n = sampler.lengths[eid]
        i = int(torch.randint(0, max(1, n - 2), (1,), generator=g))
        pix = store.episode(eid)["obs", "pixels"][:, 0]
        assert int(batch[SAMPLE_EPISODE][k]) == eid and int(batch[SAMPLE_STEP][k]) == i
        assert torch.equal(batch[START][k], pix[[0, 0]])
        assert torch.equal(batch[PAIR][k], pix[clip_indices(torch.tensor(i + 2), 4)])


def test_an_unknown_pairing_is_named():
    store = make_toy_store(tasks=1, episodes_per_task=1, image_size=16)
    with pytest.raises(InputError, match="pairing='next'"):
        LIVSubtrajectorySampler(store, "train", ValueConfig(pairing="next"))
