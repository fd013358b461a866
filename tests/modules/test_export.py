"""``flip-rl export`` and ``save_pretrained(dtype=)``: EMA weights only, optionally in half precision."""

from __future__ import annotations

import json

import pytest
import torch

from flip_rl.checkpoint import WEIGHTS, CheckpointManager, read_weights
from flip_rl.cli import main as cli_main
from flip_rl.config import PolicyConfig
from flip_rl.errors import InputError
from flip_rl.evaluation.closed_loop import check_policy_tasks
from flip_rl.evaluation.train_states import recorded_train_states
from flip_rl.modules.export import export_module
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims, load_policy
from flip_rl.modules.pretrained import CONFIG, read_provenance
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.trainers.policy import architecture

pytestmark = pytest.mark.usefixtures("one_thread")


def _sample():
    return make_synthetic_sample(
        2, history=2, horizon=4, future=5, views=2, image_size=32, grid=4, embedding_dim=16, action_horizon=16
    )


def _policy() -> PlanConditionedDiffusionPolicy:
    torch.manual_seed(0)
    policy = PlanConditionedDiffusionPolicy(
        PolicyConfig(variant="dp", hidden=32, depth=2, heads=2, inference_steps=2),
        PolicyDims.from_sample(_sample()),
    )
    policy.normalizer.set_stats(-2 * torch.ones(7), 3 * torch.ones(7))
    policy.language_encoder_name = "hashing"
    return policy.eval()


@torch.no_grad()
def _act(policy: PlanConditionedDiffusionPolicy) -> torch.Tensor:
    return policy.sample(_sample(), generator=torch.Generator().manual_seed(3))


def test_half_precision_weights_are_half_the_bytes_and_load_as_float32(tmp_path):
    policy = _policy()
    full = policy.save_pretrained(tmp_path / "full")
    half = policy.save_pretrained(tmp_path / "half", dtype=torch.float16)
    assert (half / WEIGHTS).stat().st_size < 0.55 * (full / WEIGHTS).stat().st_size
    stored = read_weights(half / WEIGHTS)
    floats = [v for v in stored.values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert json.loads((half / CONFIG).read_text())["weights_dtype"] == "float16"
    loaded = PlanConditionedDiffusionPolicy.from_pretrained(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    for k, v in loaded.state_dict().items():
        ref = policy.state_dict()[k]
        expected = ref.half().float() if ref.dtype == torch.float32 else ref
        assert torch.equal(v, expected), k
    a, b = _act(policy), _act(loaded)
    assert not torch.equal(a, b) and torch.allclose(a, b, atol=0.05), (a - b).abs().max()
    with pytest.raises(InputError, match="floating-point dtype"):
        policy.save_pretrained(tmp_path / "int", dtype=torch.int8)


def test_export_writes_a_checkpoints_ema_weights_without_optimizer_state(tmp_path, capsys):
    policy, ema = _policy(), _policy()
    with torch.no_grad():
        for p in ema.parameters():
            p.add_(0.01)
    opt = torch.optim.AdamW(policy.parameters())
    ckpt = tmp_path / "run" / "ckpt"
    CheckpointManager(ckpt, config=architecture(policy)).save(3, {"model": policy, "ema": ema}, {"opt": opt})
    assert (
        cli_main(["export", "policy", "--ckpt", str(tmp_path / "run"), "--out", str(tmp_path / "out")]) == 0
    )
    assert "exported policy" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [CONFIG, WEIGHTS]
    loaded = load_policy(tmp_path / "out")
    assert all(torch.equal(v, ema.state_dict()[k]) for k, v in loaded.state_dict().items())
    with pytest.raises(InputError, match="expected one of"):
        export_module("planner", tmp_path / "run", tmp_path / "x")
    assert (
        cli_main(["export", "policy", "--ckpt", str(tmp_path / "nothing"), "--out", str(tmp_path / "y")]) == 2
    )
    assert "nothing" in capsys.readouterr().err


def test_export_keeps_the_tasks_and_training_states_evaluation_checks(tmp_path):
    policy = _policy()
    record = {
        **architecture(policy),
        "tasks": ["libero_10/5"],
        "train_init_states": {"libero_10/5": [1000001]},
    }
    CheckpointManager(tmp_path / "run" / "ckpt", config=record).save(1, {"model": policy, "ema": policy})
    out = export_module("policy", tmp_path / "run", tmp_path / "out", "float16")
    assert read_provenance(out) == {"tasks": ["libero_10/5"], "train_init_states": {"libero_10/5": [1000001]}}
    assert recorded_train_states(out) == {"libero_10/5": [1000001]}
    check_policy_tasks(out, "libero_10", [5])
    with pytest.raises(InputError, match="trained on task"):
        check_policy_tasks(out, "libero_10", [0])
    assert read_provenance(policy.save_pretrained(tmp_path / "plain")) == {}
    assert read_provenance(tmp_path / "nothing") == {}
