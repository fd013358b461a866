"""Bad inputs to every learned module and checkpoint loader raise InputError naming the input and the expectation.

(HDF5 files with missing keys / truncated data: tests/data/test_hdf5.py and the fuzz test tests/data/test_hdf5_fuzz.py.)
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from flip_rl.config import FlipConfig, PolicyConfig
from flip_rl.data.schema import FLOW_POINTS, FUTURE_PIXELS, HISTORY_PIXELS, LANGUAGE_EMBEDDING
from flip_rl.errors import InputError
from flip_rl.modules.action import ActionShapes
from flip_rl.modules.checks import check_finite, check_last_dim, check_pixels
from flip_rl.modules.dynamics import PRED_FUTURE_PIXELS
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
from flip_rl.planners.factory import WorldShapes
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.testing.world_models import random_world_model
from flip_rl.trainers import action as action_trainer
from flip_rl.trainers import autoencoder as ae_trainer
from flip_rl.trainers import dynamics as dyn_trainer
from flip_rl.trainers import policy as policy_trainer
from flip_rl.trainers import value as value_trainer
from flip_rl.trainers.checkpoint import CheckpointError, CheckpointManager

torch.set_num_threads(1)

SHAPES = WorldShapes(history=2, views=2, image_size=32, horizon=4, num_points=16, embedding_dim=16)


def tiny_config(width: int = 32) -> FlipConfig:
    cfg = FlipConfig()
    cfg.action.hidden, cfg.action.enc_layers, cfg.action.dec_layers = width, 1, 1
    cfg.dynamics.hidden, cfg.dynamics.depth, cfg.dynamics.num_inference_steps = width, 2, 2
    cfg.autoencoder.block_out_channels, cfg.autoencoder.norm_num_groups = [width // 4] * 2, 4
    cfg.value.conv_channels, cfg.value.frame_dim, cfg.value.embed_dim = [8, 8], 16, 16
    cfg.value.language_hidden = width
    cfg.planner.num_inference_steps = 2
    return cfg


def _sample():
    return make_synthetic_sample(
        2, history=2, horizon=4, future=5, views=2, image_size=32, grid=4, embedding_dim=16, action_horizon=16
    )


@pytest.fixture(scope="module")
def modules():
    wm = random_world_model(SHAPES, tiny_config())
    pcfg = PolicyConfig(variant="fv", hidden=32, depth=2, heads=2, inference_steps=2)
    policy = PlanConditionedDiffusionPolicy(pcfg, PolicyDims.from_sample(_sample()))
    return {"action": wm.action, "dynamics": wm.dynamics, "value": wm.value, "policy": policy}


def _resize(x: torch.Tensor, size: int = 24) -> torch.Tensor:
    flat = F.interpolate(x.reshape(-1, 3, *x.shape[-2:]).float(), size=size)
    return flat.to(x.dtype).reshape(*x.shape[:-2], size, size)


def _nan(x: torch.Tensor) -> torch.Tensor:
    x = x.clone()
    x.view(-1)[3] = float("nan")
    return x


# (input key, corruption, regex the message must match); the value module reads the predicted future
PIXELS_SIZE = (HISTORY_PIXELS, _resize, r"history.*(32×32|32, 32)")
PIXELS_DTYPE = (HISTORY_PIXELS, lambda x: x.float() / 255, r"history.*uint8")
FLOW_NAN = (FLOW_POINTS, _nan, r"(flow.*points|flow plan).*finite")
LANG_DIM = (LANGUAGE_EMBEDDING, lambda x: torch.randn(x.shape[0], 8), r"language_embedding.*16")
LANG_NAN = (LANGUAGE_EMBEDDING, _nan, r"language_embedding.*finite")
FRAMES_SIZE = (PRED_FUTURE_PIXELS, _resize, r"value frames.*32×32")
FRAMES_NAN = (PRED_FUTURE_PIXELS, lambda x: _nan(x.float()), r"value frames.*finite")
VIDEO_SIZE = (FUTURE_PIXELS, _resize, r"video plan.*32")

CASES = {
    "action": [PIXELS_SIZE, PIXELS_DTYPE, FLOW_NAN, LANG_DIM, LANG_NAN],
    "dynamics": [PIXELS_SIZE, PIXELS_DTYPE, FLOW_NAN, LANG_DIM, LANG_NAN],
    "value": [FRAMES_SIZE, FRAMES_NAN, LANG_DIM, LANG_NAN],
    "policy": [PIXELS_SIZE, FLOW_NAN, LANG_DIM, LANG_NAN, VIDEO_SIZE],
}
PARAMS = [
    pytest.param(name, *case, id=f"{name}-{case[0] if isinstance(case[0], str) else '.'.join(case[0])}-{i}")
    for name, cases in CASES.items()
    for i, case in enumerate(cases)
]


@pytest.mark.parametrize("name,key,corrupt,match", PARAMS)
def test_module_rejects_bad_input_by_name(modules, name, key, corrupt, match):
    td = _sample()
    td.set(PRED_FUTURE_PIXELS, td.get(FUTURE_PIXELS)[:, :4])
    td.set(key, corrupt(td.get(key)))
    with torch.no_grad(), pytest.raises(InputError, match=match):
        modules[name](td)


def test_modules_accept_the_good_sample(modules):
    for name, module in modules.items():
        td = _sample()
        td.set(PRED_FUTURE_PIXELS, td.get(FUTURE_PIXELS)[:, :4])
        with torch.no_grad():
            out = module(td)
        assert set(map(str, module.out_keys)) <= set(map(str, out.keys(True, True))), name


def test_shared_checks_name_input_and_expectation():
    with pytest.raises(InputError, match=r"cam: expected images \.\.\.×2×3×8×8 uint8, got shape"):
        check_pixels(torch.zeros(1, 3, 3, 8, 8, dtype=torch.uint8), "cam", views=2, size=8)
    with pytest.raises(InputError, match="cam: expected dtype uint8, got torch.int64"):
        check_pixels(torch.zeros(1, 2, 3, 8, 8, dtype=torch.long), "cam", views=2, size=8)
    with pytest.raises(InputError, match="x: expected finite values, got 1 NaN/inf of 4"):
        check_finite(torch.tensor([0.0, 1.0, float("inf"), 2.0]), "x")
    with pytest.raises(InputError, match="e: expected last dimension 5"):
        check_last_dim(torch.zeros(2, 4), "e", 5)
    check_pixels(torch.rand(1, 2, 3, 8, 8), "cam", views=2, size=8, allow_float=True)


# -- checkpoints of another config -----------------------------------------------------------------
def _write(path, config, module):
    return CheckpointManager(path, config=config).save(0, {"ema": module, "model": module})


def _checkpoints(tmp_path, cfg: FlipConfig, modules, tag: str):
    """One checkpoint per loader, written with the trainers' own config records."""
    wm = random_world_model(SHAPES, cfg)
    shapes = ActionShapes(
        SHAPES.history, SHAPES.horizon, SHAPES.views, SHAPES.embedding_dim, SHAPES.image_size
    )
    ae = wm.dynamics.autoencoder
    return {
        "action": _write(
            tmp_path / tag / "action", action_trainer._arch_config(wm.action.cfg, shapes), wm.action
        ),
        "autoencoder": _write(tmp_path / tag / "ae", ae_trainer.checkpoint_config(ae, cfg.autoencoder), ae),
        "dynamics": _write(
            tmp_path / tag / "dyn",
            dyn_trainer.checkpoint_config(wm.dynamics, cfg.dynamics, cfg.autoencoder),
            wm.dynamics,
        ),
        "value": _write(
            tmp_path / tag / "value",
            value_trainer.architecture_config(wm.value.network.cfg, SHAPES.image_size, SHAPES.embedding_dim),
            wm.value,
        ),
    }


LOADERS = {
    "action": action_trainer.load_action_module,
    "autoencoder": ae_trainer.load_autoencoder,
    "dynamics": dyn_trainer.load_dynamics_module,
    "value": value_trainer.load_value_module,
    "policy": policy_trainer.load_policy,
}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, modules):
    tmp = tmp_path_factory.mktemp("ckpts")
    good = _checkpoints(tmp, tiny_config(32), modules, "good")
    policy = modules["policy"]
    good["policy"] = _write(tmp / "good" / "policy", policy_trainer.architecture(policy), policy)
    # the same records, but the weights of a module twice as wide (another config)
    wide = _checkpoints(tmp, tiny_config(64), modules, "wide")
    wcfg = dataclasses.replace(policy.cfg, hidden=64)
    wpolicy = PlanConditionedDiffusionPolicy(wcfg, policy.dims)
    wide["policy"] = _write(tmp / "wide" / "policy", policy_trainer.architecture(wpolicy), wpolicy)
    return good, wide


@pytest.mark.parametrize("name", sorted(LOADERS))
def test_loader_reads_its_own_checkpoint(ckpts, name):
    good, _ = ckpts
    assert LOADERS[name](good[name]) is not None


@pytest.mark.parametrize("name", sorted(LOADERS))
def test_loader_rejects_another_modules_checkpoint(ckpts, name):
    good, _ = ckpts
    other = good["value" if name != "value" else "action"]
    with pytest.raises(CheckpointError, match=r"not a.*checkpoint"):
        LOADERS[name](other)


@pytest.mark.parametrize("name", sorted(LOADERS))
def test_loader_rejects_weights_of_another_config(ckpts, name):
    good, wide = ckpts
    meta_good = (good[name] / "meta.json").read_text()
    (wide[name] / "meta.json").write_text(meta_good)  # narrow config record, wide weights
    with pytest.raises(CheckpointError, match=r"weights of 'ema' do not fit the model"):
        LOADERS[name](wide[name])


def test_action_checkpoint_without_image_size_still_loads(ckpts, tmp_path):
    """Checkpoints written before ActionShapes recorded the image size load (unchecked size); unknown
    shape fields give a CheckpointError naming them."""
    import json
    import shutil

    good, _ = ckpts
    old = tmp_path / "old"
    shutil.copytree(good["action"], old)
    meta = json.loads((old / "meta.json").read_text())
    assert meta["config"]["shapes"].pop("image_size") == SHAPES.image_size
    (old / "meta.json").write_text(json.dumps(meta))
    module = action_trainer.load_action_module(old)
    assert module.shapes.image_size is None
    assert action_trainer.load_action_module(good["action"]).shapes.image_size == SHAPES.image_size
    meta["config"]["shapes"]["frame_rate"] = 20
    (old / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"action shapes .*frame_rate.* do not fit"):
        action_trainer.load_action_module(old)
