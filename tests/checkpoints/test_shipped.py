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


def sample_for(dims, batch: int):
    """A synthetic model-sample batch of ``batch`` rows in the shapes of a policy's ``dims``."""
    return make_synthetic_sample(
        batch,
        history=dims.history,
        horizon=dims.plan_horizon,
        views=dims.views,
        image_size=dims.image_size,
        grid=int(dims.num_points**0.5),
        embedding_dim=dims.embedding_dim,
        proprio_dim=dims.proprio_dim,
        action_horizon=dims.action_horizon,
    )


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
    td = sample_for(dims, 2)
    with torch.no_grad():
        actions = policy.sample(td, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (2, dims.action_horizon, dims.action_dim)
    assert torch.isfinite(actions).all()


WORLD_MODELS = sorted(p.parent.parent for p in ROOT.glob("*/action/" + CONFIG))


def test_every_shipped_world_model_has_its_three_modules():
    assert WORLD_MODELS, f"no world model under {ROOT}"
    for root in WORLD_MODELS:
        for name in ("action", "dynamics", "value"):
            doc = json.loads((root / name / CONFIG).read_text())
            assert doc["weights_dtype"] == "float16", f"{root / name}: {doc['weights_dtype']}"


@pytest.mark.parametrize("root", WORLD_MODELS, ids=lambda p: p.name)
def test_a_shipped_world_model_plans_for_its_fv_policy(root):
    from flip_rl.config import load_config
    from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING, PLAN_FLOW, PLAN_VIDEO
    from flip_rl.data.spec import DataSpec
    from flip_rl.planners.beam_search import BeamSearchPlanner
    from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env

    policy = PlanConditionedDiffusionPolicy.from_pretrained(root / "policy_fv")
    dims = policy.dims
    shapes = WorldShapes.from_spec(DataSpec.from_policy_dims(dims, "shipped policy_fv"))
    cfg = load_config("tiny", ["planner.num_inference_steps=2"])
    world_model = load_world_model(root, cfg.planner)
    start = sample_for(dims, 1)[0].select(HISTORY_PIXELS, LANGUAGE_EMBEDDING)
    env = make_world_model_env(world_model, shapes, start=start)
    with torch.no_grad():
        plan = BeamSearchPlanner(env, cfg.planner)(env.reset())
    flow, video = plan.get(PLAN_FLOW), plan.get(PLAN_VIDEO)
    assert flow.shape[-4:] == (dims.views, dims.plan_horizon, dims.num_points, 2)
    assert torch.isfinite(flow).all()
    assert video.dtype == torch.uint8 and video.shape[-3:] == (3, dims.image_size, dims.image_size)
