"""A policy checkpoint records the tasks it was trained on; a closed-loop eval of other tasks is refused."""

import pytest
import torch
from agents.agent_fakes import _policy

from flip_rl.checkpoint import CheckpointManager
from flip_rl.config import FlipConfig
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import check_policy_tasks, evaluate_closed_loop
from flip_rl.trainers import policy as policy_trainer

torch.set_num_threads(1)


class _Store:
    meta = {"language_encoder": "hash:8"}
    episodes = [
        {"suite": "libero_10", "task_id": 5, "has_action": True},
        {"suite": "libero_10", "task_id": 0, "has_action": False},  # action-free video: not a policy task
        {"suite": "libero_10", "task_id": 3, "has_action": True, "dropped": "damaged"},
    ]


def test_policy_checkpoint_of_another_task_set_is_refused(tmp_path):
    policy = _policy("dp")
    desc = policy_trainer.architecture(policy, _Store())
    assert desc["tasks"] == ["libero_10/5"]  # recorded at training time
    CheckpointManager(tmp_path / "policy" / "ckpt", config=desc).save(1, {"ema": policy})
    with pytest.raises(InputError, match=r"trained on task\(s\) libero_10/5; the eval asks for libero_10/0"):
        evaluate_closed_loop(
            FlipConfig(),
            tmp_path / "policy",
            suite="libero_10",
            tasks=[0],
            episodes=1,
            num_init_states=lambda t: 50,
        )
    check_policy_tasks(tmp_path / "policy", "libero_10", [5])  # its own task passes
    check_policy_tasks(tmp_path / "policy" / "ckpt", "libero_10", [5])
    # a checkpoint written before checkpoints recorded their tasks is not checked
    old = policy_trainer.architecture(policy, None)
    assert "tasks" not in old
    CheckpointManager(tmp_path / "old" / "ckpt", config=old).save(1, {"ema": policy})
    check_policy_tasks(tmp_path / "old", "libero_10", [0])
