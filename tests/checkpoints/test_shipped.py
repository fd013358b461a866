"""The checkpoints shipped under ``checkpoints/`` load, record their training data and act with their shapes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from flip_rl.checkpoint import WEIGHTS
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy
from flip_rl.modules.pretrained import CONFIG, read_provenance
from flip_rl.testing.samples import make_synthetic_sample

pytestmark = pytest.mark.usefixtures("one_thread")

ROOT = Path(__file__).resolve().parents[2] / "checkpoints"
POLICIES = sorted(p.parent for p in ROOT.glob("*/policy_*/" + CONFIG))
MAX_MB = 40  # the shipped checkpoints together


def test_there_are_shipped_policies_within_the_size_budget():
    assert POLICIES, f"no policy under {ROOT}"
    total = sum(f.stat().st_size for f in ROOT.rglob("*") if f.is_file()) / 2**20
    assert total <= MAX_MB, f"checkpoints/ holds {total:.1f} MiB; expected <= {MAX_MB}"


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_a_shipped_policy_loads_records_its_task_and_acts(path):
    doc = json.loads((path / CONFIG).read_text())
    assert doc["weights_dtype"] == "float16" and (path / WEIGHTS).is_file()
    provenance = read_provenance(path)
    assert provenance["tasks"] and provenance["train_init_states"]
    policy = PlanConditionedDiffusionPolicy.from_pretrained(path)
    dims = policy.dims
    td = make_synthetic_sample(
        2,
        history=dims.history,
        horizon=dims.plan_horizon,
        views=dims.views,
        image_size=dims.image_size,
        grid=int(dims.num_points**0.5),
        embedding_dim=dims.embedding_dim,
        proprio_dim=dims.proprio_dim,
        action_horizon=dims.action_horizon,
    )
    with torch.no_grad():
        actions = policy.sample(td, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (2, dims.action_horizon, dims.action_dim)
    assert torch.isfinite(actions).all()
