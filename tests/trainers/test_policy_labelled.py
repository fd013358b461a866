"""policy.labelled_episodes_per_task = N: only the first N training episodes of each task (by id) are sampled
for the policy's loss and fit its normaliser; asking for more than a task has is one InputError."""

from __future__ import annotations

import pytest
import torch

from flip_rl.checkpoint import TRAIN_INIT_STATES, read_meta
from flip_rl.config import load_config
from flip_rl.data.schema import ACTION, EPISODE
from flip_rl.data.store import ClipStore, StoreError
from flip_rl.errors import InputError
from flip_rl.testing.stores import synthetic_episode
from flip_rl.trainers.policy import action_stats, labelled_episodes, train

torch.set_num_threads(1)

BIG = 50.0  # the actions of each task's last training episode: outside every labelled episode's range


def _store(path, tasks=2, episodes_per_task=4):
    """Ids alternate tasks (0, 1, 0, 1, ...); each task's first episode is val, its last one's actions are
    BIG; episode k of a task starts from init state k."""
    store = ClipStore.create(
        path, image_size=32, views=["view0"], grid=4, horizon=4, proprio_dim=9, language_encoder="hash:16"
    )
    g = torch.Generator().manual_seed(0)
    for k in range(episodes_per_task):
        for task in range(tasks):
            rows = synthetic_episode(20, image_size=32, generator=g)
            if k == episodes_per_task - 1:
                rows.set(ACTION, torch.full_like(rows.get(ACTION), BIG))
            store.add_episode(
                rows,
                language=f"synthetic task {task}",
                success=True,
                source=f"synthetic/{task}/{k}",
                suite="libero_10",
                task_id=task,
                init_state_id=k,
            )
    return store


def _cfg(labelled: int):
    overrides = {
        "policy.hidden": 32,
        "policy.depth": 2,
        "policy.heads": 2,
        "policy.random_shift": 0,
        "policy.inference_steps": 1,
        "policy.eval_batches": 1,
        "policy.eval_steps_sweep": "[1]",
        "policy.train.steps": 3,
        "policy.train.batch_size": 8,
        "policy.train.logger": "''",
        "annotate.horizon": 4,
        "policy.labelled_episodes_per_task": labelled,
    }
    return load_config("tiny", [f"{k}={v}" for k, v in overrides.items()])


def _recording(store):
    """Make ``store.sample`` note the episodes of each training batch."""
    seen: list[int] = []
    sample = store.sample

    def recording(batch_size, split="train", generator=None, **kw):
        batch = sample(batch_size, split=split, generator=generator, **kw)
        if split == "train":
            seen.extend(batch.get(EPISODE).tolist())
        return batch

    store.sample = recording
    return seen


def test_only_the_first_n_episodes_of_each_task_reach_the_loss_and_the_normaliser(tmp_path):
    store = _store(tmp_path / "store")
    assert store.episode_ids("train") == [2, 3, 4, 5, 6, 7]  # ids 0, 1: the tasks' val episodes
    assert labelled_episodes(store, 2) == {"libero_10/0": [2, 4], "libero_10/1": [3, 5]}
    seen = _recording(store)
    summary = train(_cfg(2), store, str(tmp_path / "run"), progress=False)
    assert summary["labelled_episodes"] == {"libero_10/0": 2, "libero_10/1": 2}
    assert seen and set(seen) <= {2, 3, 4, 5}
    low, high = action_stats(store, episodes=[2, 3, 4, 5])
    assert summary["action_high"] == high.tolist() and max(summary["action_high"]) < BIG
    assert summary["action_low"] == low.tolist()
    # the checkpoint records the init states of every training demo (the world model sees all of them)
    record = read_meta(tmp_path / "run" / "ckpt")["config"][TRAIN_INIT_STATES]
    assert record == {"libero_10/0": [1, 2, 3], "libero_10/1": [1, 2, 3]}

    # 0 = all: the BIG episodes are sampled and set the normaliser's range
    seen.clear()
    summary = train(_cfg(0), store, str(tmp_path / "all"), progress=False)
    assert summary["labelled_episodes"] == {"libero_10/0": 3, "libero_10/1": 3}
    assert max(summary["action_high"]) == BIG and set(seen) <= {2, 3, 4, 5, 6, 7}


def test_more_labelled_episodes_than_a_task_has_is_an_error(tmp_path):
    store = _store(tmp_path / "store")
    with pytest.raises(InputError, match=r"=4: libero_10/0 has 3 action-labelled 'train' episode\(s\)"):
        train(_cfg(4), store, str(tmp_path / "run"), progress=False)
    with pytest.raises(InputError, match="expected an int >= 0"):
        labelled_episodes(store, -1)
    assert not (tmp_path / "run" / "ckpt").exists()


def test_the_store_samples_only_the_episodes_asked_for(tmp_path):
    store = _store(tmp_path / "store")
    g = torch.Generator().manual_seed(0)
    assert set(store.sample(64, generator=g, episodes=[3, 6]).get(EPISODE).tolist()) == {3, 6}
    with pytest.raises(StoreError, match=r"not all 'train' episodes \(not: \[0\]\)"):
        store.sample(4, episodes=[0, 3])
