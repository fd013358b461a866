"""``flip-rl eval policy``: offline with ``--store``, the closed loop without; the world model beside the policy."""

from __future__ import annotations

import pytest

from flip_rl import cli
from flip_rl.config import load_config
from flip_rl.errors import InputError
from flip_rl.evaluation import dispatch as evaluation
from flip_rl.trainers import policy as policy_trainer


def _policy_run(tmp_path):
    ckpt = tmp_path / "runs" / "tiny" / "policy" / "ckpt"
    (ckpt / "step_00000002").mkdir(parents=True)
    (ckpt / "step_00000002" / "meta.json").write_text("{}")
    (ckpt / "latest").write_text("step_00000002")
    return ckpt


def test_the_offline_evaluation_names_the_closed_loop_without_a_store(tmp_path):
    with pytest.raises(InputError, match="evaluate_closed_loop"):
        policy_trainer.evaluate(load_config("tiny"), None, _policy_run(tmp_path))


def test_the_world_model_is_the_run_above_the_policy(tmp_path):
    ckpt = _policy_run(tmp_path)
    run = tmp_path / "runs" / "tiny"
    for given in (ckpt.parent, ckpt, ckpt / "step_00000002"):
        assert evaluation.world_model_dir_of(given) == run


def test_eval_policy_routes_on_the_store(tmp_path, monkeypatch):
    ckpt = _policy_run(tmp_path)
    seen = {}

    def closed_loop(cfg, policy_ckpt, world_model_dir, out_dir=None):
        seen.update(kind="closed_loop", ckpt=policy_ckpt, world_model=world_model_dir)
        return {}

    def offline(cfg, store, ckpt, out_dir=None):
        seen.update(kind="offline", store=store)
        return {}

    monkeypatch.setattr(evaluation, "evaluate_closed_loop", closed_loop)
    monkeypatch.setattr(policy_trainer, "evaluate", offline)
    assert cli.main(["eval", "policy", "--ckpt", str(ckpt)]) == 0
    assert seen == {"kind": "closed_loop", "ckpt": ckpt, "world_model": tmp_path / "runs" / "tiny"}
    store = tmp_path / "store"
    store.mkdir()
    assert cli.main(["eval", "policy", "--ckpt", str(ckpt), "--store", str(store)]) == 0
    assert seen["kind"] == "offline" and seen["store"] == str(store)
