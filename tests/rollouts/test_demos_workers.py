"""Multi-worker demo collection yields whole episodes, and a part of an episode is never written.

The fast tests use a stand-in for flip_rl's LIBERO env (same keys: ``"init_state_id"``, ``"expert_action"``,
``("obs", "proprio")``, done / terminated / truncated, ``set_init_state_sequence``), built by picklable
factories so that TorchRL's worker processes can make it. The consumer takes longer than torchrl 0.15's
one-second hand-over per episode, as collect_task's rendering and writing do: the MultiAsyncCollector's
workers drop batches then (the trajectories assembled from the rest start mid-episode or have holes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from flip_rl.config import CollectConfig, EnvConfig
from flip_rl.data.hdf5 import validate_libero_hdf5
from flip_rl.data.schema import INIT_STATE_ID, PROPRIO, STEP_COUNT, TRAJ_IDS
from flip_rl.errors import PartialEpisodeError
from flip_rl.rollouts import demos
from flip_rl.rollouts.demos import (
    check_whole_episode,
    collect_task,
    expert_action_policy,
    make_episode_collector,
    with_step_count,
)

from .stand_in_expert import DescendingExpert

TASK = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"


def episode_length(init_state_id: int) -> int:
    return 5 + init_state_id % 4  # 5 .. 8 steps: episodes of several batches, of different lengths


class StandInLiberoEnv(EnvBase):
    """Episode k starts at ``sequence[k % len]``; its proprio counts the steps from the reset, and it is done
    (terminated, "success") after :func:`episode_length` steps of its init state."""

    def __init__(self, init_state_ids: list[int]):
        super().__init__(batch_size=[])
        self.sequence = [int(i) for i in init_state_ids]
        self.episodes = 0
        self.current = -1
        self.elapsed = 0
        self.observation_spec = Composite(
            obs=Composite(proprio=Unbounded(shape=(1,), dtype=torch.float32), shape=()),
            init_state_id=Unbounded(shape=(1,), dtype=torch.int64),
            expert_action=Bounded(low=-1.0, high=1.0, shape=(7,), dtype=torch.float32),
            success=Categorical(2, dtype=torch.bool, shape=(1,)),
            shape=(),
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(7,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,)),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,)),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,)),
            shape=(),
        )

    def _obs(self, success: bool) -> TensorDict:
        return TensorDict(
            {
                "obs": {"proprio": torch.tensor([float(self.elapsed)])},
                "init_state_id": torch.tensor([self.current]),
                "expert_action": torch.zeros(7),
                "success": torch.tensor([success]),
            },
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.current = self.sequence[self.episodes % len(self.sequence)]
        self.episodes += 1
        self.elapsed = 0
        return self._obs(False).update(self.full_done_spec.zero())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.elapsed += 1
        done = self.elapsed >= episode_length(self.current)
        out = self._obs(done)
        out["reward"] = torch.tensor([float(done)])
        out["done"] = out["terminated"] = torch.tensor([done])
        out["truncated"] = torch.tensor([False])
        return out

    def _set_seed(self, seed: int | None) -> None:
        pass


@dataclass
class StandInFactory:
    """Picklable, like ExpertEnvFactory: the stand-in env with TorchRL's StepCounter, as collect_task's."""

    init_state_ids: list[int]

    def __call__(self):
        return with_step_count(StandInLiberoEnv(self.init_state_ids))


def _slow_consumer(collector, episodes: int, seconds: float = 1.2) -> list[TensorDictBase]:
    trajs = []
    try:
        for traj in collector:
            trajs.append(traj.clone())
            if len(trajs) >= episodes:
                break
            time.sleep(seconds)  # rendering and writing the episode (> torchrl's 1 s hand-over)
    finally:
        collector.shutdown()
    return trajs


def test_two_workers_yield_whole_episodes_to_a_slow_consumer():
    ids = list(range(10, 16))
    factories = [StandInFactory(ids[k::2]) for k in range(2)]
    collector = make_episode_collector(factories, expert_action_policy(), frames_per_batch=4)
    trajs = _slow_consumer(collector, episodes=4)
    seen = set()
    for traj in trajs:
        check_whole_episode(traj, "stand-in")
        init = int(traj[INIT_STATE_ID][0])
        assert init in ids and init not in seen
        seen.add(init)
        n = episode_length(init)
        assert traj.batch_size[0] == n
        assert torch.equal(traj[PROPRIO].reshape(-1), torch.arange(n, dtype=torch.float32))
        assert torch.equal(traj[STEP_COUNT].reshape(-1), torch.arange(n))
    assert len(seen) == 4


def _whole_episode(init_state_id: int = 3) -> TensorDictBase:
    env = StandInFactory([init_state_id])()
    try:
        return env.rollout(20, expert_action_policy(), break_when_any_done=True)
    finally:
        env.close()


def test_whole_episode_check_accepts_an_episode():
    traj = _whole_episode()
    assert traj.batch_size[0] == episode_length(3)
    check_whole_episode(traj, "stand-in")


@pytest.mark.parametrize(
    "cut, message",
    [
        (
            lambda t: t[3:],
            r"stand-in: init state 3: .* starts at step 3, not at its reset \(its head is missing\)",
        ),
        (lambda t: t[:4], r"stand-in: init state 3: .* its last step is not done \(its tail is missing\)"),
        (
            lambda t: torch.cat([t[:2], t[4:]]),
            r"stand-in: init state 3: .* its steps jump from 1 to 4 at row 2 \(frames are missing\)",
        ),
        (
            lambda t: torch.cat([t, _whole_episode(5)]),
            r"stand-in: init state 3: .* rows of init states \[3, 5\].* done at row 7, before its last row",
        ),
    ],
    ids=["tail", "head", "gap", "two_episodes"],
)
def test_whole_episode_check_rejects_parts_of_episodes(cut, message):
    with pytest.raises(PartialEpisodeError, match=message):
        check_whole_episode(cut(_whole_episode()), "stand-in")


def test_whole_episode_check_names_mixed_trajectory_ids_and_a_missing_step_count():
    traj = _whole_episode()
    traj.set(TRAJ_IDS, torch.tensor([0] * 4 + [1] * 4))
    with pytest.raises(PartialEpisodeError, match=r"rows of collector trajectories \[0, 1\]"):
        check_whole_episode(traj, "stand-in")
    with pytest.raises(PartialEpisodeError, match="no 'step_count' entry"):
        check_whole_episode(_whole_episode().exclude(STEP_COUNT), "stand-in")


class StandInExpert(DescendingExpert):
    """Moves the arm down a little; finished after 3 steps (then the episode ends: a failure)."""

    steps_to_finish = 3


def test_collect_task_refuses_a_partial_episode_and_keeps_what_was_written(tmp_path, monkeypatch):
    """A collector that hands over a tail: collect_task raises, naming the task and init state; the episode
    written before it stays, and the tail is written nowhere."""
    made = demos.make_episode_collector

    class CutsTheSecondEpisode:
        def __init__(self, collector):
            self.collector = collector

        def __iter__(self):
            for k, traj in enumerate(self.collector):
                yield traj if k == 0 else traj[2:]

        def shutdown(self):
            self.collector.shutdown()

    monkeypatch.setattr(demos, "make_episode_collector", lambda *a, **k: CutsTheSecondEpisode(made(*a, **k)))
    with pytest.raises(
        PartialEpisodeError, match=rf"{TASK}: init state 4: .* starts at step 2.*was not written"
    ):
        collect_task(
            "libero_10",
            0,
            2,
            tmp_path,
            image_size=16,
            views=["agentview"],
            init_state_offset=3,
            env_cfg=EnvConfig(settle_steps=2),
            collect_cfg=CollectConfig(max_steps=12, steps_after_finished=1, frames_per_batch=4),
            expert_factory=lambda s, t: StandInExpert(TASK),
            env_kwargs={"hard_reset": False},
            progress=False,
        )
    fails = tmp_path / "failures" / f"{TASK}_failures.hdf5"
    assert validate_libero_hdf5(fails).demos == ["demo_0"]
    with h5py.File(fails) as f:
        assert (
            f["data/demo_0"].attrs["init_state_id"] == 3 and f["data/demo_0/actions"].shape[0] == 4
        )  # 3 plan steps + 1
    assert not (tmp_path / f"{TASK}_demo.hdf5").exists()
    assert not list(tmp_path.rglob(".*.tmp"))


HOME_EE_POS = np.array([-0.298, 0.0, 1.173])  # the end effector at every reset of LIBERO-10 task 5


@pytest.mark.slow  # two LIBERO processes and the real expert: ~1.5 min on 2 cores
def test_two_libero_workers_collect_whole_demos(tmp_path):
    summary = collect_task(
        "libero_10",
        5,
        3,
        tmp_path,
        image_size=16,
        views=["agentview"],
        collect_cfg=CollectConfig(placements="random", workers=2),
        workers=2,
        progress=False,
    )
    assert summary["collector"] == "MultiSyncCollector"
    with h5py.File(summary["file"]) as f:
        groups = [f["data"][d] for d in validate_libero_hdf5(summary["file"]).demos]
        assert len(groups) == 3 == len({g.attrs["init_state_id"] for g in groups})
        for g in groups:  # each starts at its reset, not mid-motion, and ends at its first successful step
            assert np.allclose(g["obs/ee_pos"][0], HOME_EE_POS, atol=2e-3), g.attrs["init_state_id"]
            rewards = g["rewards"][:]
            assert rewards[-1] == 1 and rewards[:-1].sum() == 0
