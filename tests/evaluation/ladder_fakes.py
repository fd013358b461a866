"""Stand-ins for the ladder tests: an env with an expert inside, a policy env stamping its init state, a store."""

from __future__ import annotations

import h5py
import torch
from agents.agent_fakes import CountingEnv
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from flip_rl.data.schema import EXPERT_ACTION


class Crash(RuntimeError):
    pass


class ExpertEnv(EnvBase):
    """Starts its episodes at ``init_ids`` in turn; its in-env "expert" proposes ``t / 10`` on every action
    dimension at step t. Even init states succeed at step 3, odd ones stop at the 6-step limit. ``started``
    receives (task, init) per episode, ``actions`` the first action value of every step;
    ``crash = (episode k, step)`` raises there."""

    max_episode_steps = 6

    def __init__(self, task_id, init_ids, started, actions, crash=None):
        super().__init__(batch_size=[])
        self.observation_spec = Composite(
            expert_action=Unbounded(shape=(7,)),
            success=Unbounded(shape=(1,), dtype=torch.bool),
            init_state_id=Unbounded(shape=(1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1, 1, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self.task_id, self.init_ids, self.started, self.actions = task_id, list(init_ids), started, actions
        self.crash, self.episode, self.t, self.init = crash, -1, 0, -1

    def _obs(self, success=False):
        return TensorDict(
            {
                EXPERT_ACTION: torch.full((7,), self.t / 10),
                "success": torch.tensor([success]),
                "init_state_id": torch.tensor([self.init]),
            },
            [],
        )

    def _reset(self, td=None, **kwargs):
        self.episode += 1
        self.t, self.init = 0, self.init_ids[self.episode % len(self.init_ids)]
        self.started.append((self.task_id, self.init))
        out = self._obs()
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, td):
        if self.crash is not None and (self.episode, self.t) == self.crash:
            raise Crash(f"simulator died in episode {self.episode}")
        self.actions.append(float(td["action"][0]))
        self.t += 1
        success = self.init % 2 == 0 and self.t >= 3
        out = self._obs(success)
        done = torch.tensor([success or self.t >= self.max_episode_steps])
        out.update({"reward": torch.zeros(1), "done": done, "terminated": done})
        return out

    def _set_seed(self, seed):
        return seed


def expert_env_factory(started, actions, crash=None):
    """``make_env(task_id, init_ids)`` of :class:`ExpertEnv`; ``crash[task_id] = (episode, step)``."""

    def make_env(task_id, init_ids):
        return ExpertEnv(task_id, init_ids, started, actions, (crash or {}).get(task_id))

    return make_env


class InitStateEnv(CountingEnv):
    """A CountingEnv starting its episodes at ``init_ids`` in turn (stamped as ``group_id``); even init states
    succeed at step 5, odd ones run to the 12-step limit; ``crash = (episode k, step)`` raises there."""

    def __init__(self, task_id, init_ids, started, crash=None):
        super().__init__(length=12)
        self.observation_spec["group_id"] = Unbounded(shape=(1,), dtype=torch.int64)
        self.task_id, self.init_ids, self.started, self.crash = task_id, list(init_ids), started, crash
        self.episode, self.init = -1, -1

    def _obs(self):
        out = super()._obs()
        out["group_id"] = torch.tensor([self.init])
        return out

    def _reset(self, td=None, **kwargs):
        self.episode += 1
        self.init = self.init_ids[self.episode % len(self.init_ids)]
        self.success_at = 5 if self.init % 2 == 0 else None
        return super()._reset(td, **kwargs)

    def _step(self, td):
        if self.t == 0:
            self.started.append((self.task_id, self.init))
        if self.crash is not None and (self.episode, self.t) == self.crash:
            raise Crash(f"simulator died in episode {self.episode}")
        return super()._step(td)


def policy_env_factory(started, crash=None):
    """``make_env(task_id, init_ids)`` of :class:`InitStateEnv` (with an InitTracker, as the closed loop's)."""

    def make_env(task_id, init_ids):
        return TransformedEnv(
            InitStateEnv(task_id, init_ids, started, (crash or {}).get(task_id)), InitTracker()
        )

    return make_env


class FakeStore:
    """What the ladder reads of a ClipStore: ``episodes`` (with their source demo) and ``episode_ids(split)``.
    ``demos``: (suite, task_id, init_state_id, split) per episode, written as attrs of one HDF5 file."""

    def __init__(self, path, demos):
        self._episodes = []
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            for i, (suite, task_id, init, split) in enumerate(demos):
                data.create_group(f"demo_{i}").attrs["init_state_id"] = init
                self._episodes.append(
                    {
                        "file": str(path),
                        "demo": f"demo_{i}",
                        "suite": suite,
                        "task_id": task_id,
                        "split": split,
                    }
                )

    @property
    def episodes(self):
        return [dict(e) for e in self._episodes]

    def episode_ids(self, split=None):
        return [i for i, e in enumerate(self._episodes) if split is None or e["split"] == split]
