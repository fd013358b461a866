"""``eval.planner=oracle``: the closed loop of the f / v / fv policies on the oracle planner's plans."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from flip_rl import cli
from flip_rl.checkpoint import CheckpointManager
from flip_rl.config import PolicyConfig, load_config
from flip_rl.errors import InputError
from flip_rl.evaluation import dispatch as evaluation
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims

DIMS = PolicyDims(
    history=2, views=2, image_size=32, proprio_dim=15, embedding_dim=384, plan_horizon=8, num_points=64
)


def _policy_run(tmp_path, variant: str):
    """A random tiny policy checkpoint of ``variant`` at 32 px, recorded as trained on libero_10 task 5."""
    cfg = PolicyConfig(
        variant=variant, hidden=16, depth=1, heads=2, inference_steps=2, image_patch=8, image_tokens=1
    )
    torch.manual_seed(0)
    policy = PlanConditionedDiffusionPolicy(cfg, DIMS)
    config = {
        "policy": dataclasses.asdict(cfg),
        "dims": dataclasses.asdict(DIMS),
        "language_encoder": "minilm",
        "tasks": ["libero_10/5"],
    }
    ckpt = tmp_path / "runs" / variant / "policy" / "ckpt"
    CheckpointManager(ckpt, config=config).save(0, {"ema": policy})
    return ckpt


def test_eval_planner_oracle_routes_to_the_oracle_evaluation(tmp_path, monkeypatch):
    ckpt = _policy_run(tmp_path, "fv")
    seen = {}

    def oracle(cfg, policy_ckpt, out_dir=None):
        seen.update(kind="oracle", ckpt=policy_ckpt)
        return {}

    monkeypatch.setattr(evaluation, "evaluate_with_oracle_plans", oracle)
    assert cli.main(["eval", "policy", "--ckpt", str(ckpt), "eval.planner=oracle"]) == 0
    assert seen == {"kind": "oracle", "ckpt": ckpt}


def test_an_unknown_eval_planner_is_refused(tmp_path):
    cfg = load_config("tiny", ["eval.planner=perfect"])
    with pytest.raises(InputError, match="eval.planner='perfect'"):
        evaluation.evaluate_policy(cfg, None, _policy_run(tmp_path, "fv"))


def test_the_oracle_evaluation_needs_one_worker(tmp_path):
    cfg = load_config("tiny", ["eval.planner=oracle", "eval.workers=2"])
    with pytest.raises(InputError, match="eval.workers must be 1"):
        evaluation.evaluate_policy(cfg, None, _policy_run(tmp_path, "fv"))


def test_a_policy_without_a_plan_gets_no_oracle(tmp_path):
    with pytest.raises(InputError, match="takes no plan"):
        evaluation.make_oracle_agent(load_config("tiny"), _policy_run(tmp_path, "dp"))


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["f", "fv"])
def test_an_oracle_plan_episode_runs_in_libero(tmp_path, variant):
    """One short episode of libero_10 task 5 at 32 px: the agent replans every 8 steps on oracle plans."""
    cfg = load_config(
        "tiny", ["env.tasks=[5]", "eval.planner=oracle", "eval.max_episode_steps=17", "eval.video=false"]
    )
    result = evaluation.evaluate_with_oracle_plans(
        cfg, _policy_run(tmp_path, variant), out_dir=tmp_path / "eval"
    )
    (episode,) = result["per_episode"]["libero_10/5"]
    assert episode["length"] == 17 and episode["planning_seconds"] > 0
    assert (tmp_path / "eval" / "closed_loop.json").exists()
