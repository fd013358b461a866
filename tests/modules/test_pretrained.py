"""save_pretrained / from_pretrained of every module class: round trips give identical outputs, training
checkpoints load through the same rule (EMA weights), bad directories and damaged weights are one
CheckpointError naming the path."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from flip_rl.checkpoint import WEIGHTS, CheckpointError, CheckpointManager
from flip_rl.config import FlipConfig, PolicyConfig
from flip_rl.data.schema import FUTURE_PIXELS
from flip_rl.modules.action import FlowCVAE, PretrainedActionModule, load_action_module
from flip_rl.modules.action_diffusion import FlowDiffusion
from flip_rl.modules.autoencoder import LatentAutoencoder, load_autoencoder
from flip_rl.modules.dynamics import PRED_FUTURE_PIXELS, FlowConditionedVideoDiT, load_dynamics_module
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims, load_policy
from flip_rl.modules.pretrained import CONFIG, FORMAT, is_pretrained_dir
from flip_rl.modules.value import STATE_VALUE, LIVValue, load_value_module
from flip_rl.planners.factory import WorldShapes, load_world_model
from flip_rl.testing.samples import make_synthetic_sample
from flip_rl.testing.world_models import random_world_model
from flip_rl.trainers import action as action_trainer
from flip_rl.trainers import autoencoder as ae_trainer
from flip_rl.trainers import dynamics as dyn_trainer
from flip_rl.trainers import policy as policy_trainer
from flip_rl.trainers import value as value_trainer

pytestmark = pytest.mark.usefixtures("one_thread")

SHAPES = WorldShapes(history=2, views=2, image_size=32, horizon=4, num_points=16, embedding_dim=16)


def tiny_config() -> FlipConfig:
    cfg = FlipConfig()
    cfg.action.hidden, cfg.action.enc_layers, cfg.action.dec_layers = 32, 1, 1
    cfg.dynamics.hidden, cfg.dynamics.depth, cfg.dynamics.num_inference_steps = 32, 2, 2
    cfg.autoencoder.block_out_channels, cfg.autoencoder.norm_num_groups = [8, 8], 4
    cfg.value.conv_channels, cfg.value.frame_dim, cfg.value.embed_dim = [8, 8], 16, 16
    cfg.value.language_hidden = 32
    return cfg


def _sample() -> object:
    td = make_synthetic_sample(
        2, history=2, horizon=4, future=5, views=2, image_size=32, grid=4, embedding_dim=16, action_horizon=16
    )
    td.set(PRED_FUTURE_PIXELS, td.get(FUTURE_PIXELS)[:, :4])
    return td


def _perturb(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Move every parameter off its initialisation (a rebuilt module cannot match by chance)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    return module.eval()


def _policy() -> PlanConditionedDiffusionPolicy:
    cfg = PolicyConfig(variant="fv", hidden=32, depth=2, heads=2, inference_steps=2)
    policy = PlanConditionedDiffusionPolicy(cfg, PolicyDims.from_sample(_sample()))
    policy.normalizer.set_stats(-2 * torch.ones(7), 3 * torch.ones(7))
    policy.language_encoder_name = "hashing"
    return policy


@pytest.fixture(scope="module")
def modules() -> dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    cfg = tiny_config()
    wm = random_world_model(SHAPES, cfg)
    dcfg = dataclasses.replace(cfg.action, variant="diffusion", diffusion_inference_steps=2)
    diffusion = PretrainedActionModule.build_pretrained(
        {"action": dataclasses.asdict(dcfg), "shapes": dataclasses.asdict(wm.action.shapes)}, "-"
    )
    ae = wm.dynamics.autoencoder
    ae.shift.fill_(0.1)
    ae.scale.fill_(0.7)
    out = {
        "action": wm.action,
        "action_diffusion": diffusion,
        "dynamics": wm.dynamics,
        "value": wm.value,
        "autoencoder": ae,
        "policy": _policy(),
    }
    for i, m in enumerate(out.values()):
        _perturb(m, seed=i)
    return out


def _gen() -> torch.Generator:
    return torch.Generator().manual_seed(7)


OUTPUTS = {  # one deterministic output of each module on the synthetic sample
    "action": lambda m, td: m.generate(td, 2, generator=_gen()),
    "action_diffusion": lambda m, td: m.generate(td, 2, generator=_gen()),
    "dynamics": lambda m, td: m.generate(td, num_inference_steps=2, generator=_gen())[
        "pred_future", "latents"
    ],
    "value": lambda m, td: m(td)[STATE_VALUE],
    "autoencoder": lambda m, td: m.encode(td["history", "pixels"].flatten(0, 2)),
    "policy": lambda m, td: m.sample(td, generator=_gen()),
}
CLASSES = {
    "action": FlowCVAE,
    "action_diffusion": FlowDiffusion,
    "dynamics": FlowConditionedVideoDiT,
    "value": LIVValue,
    "autoencoder": LatentAutoencoder,
    "policy": PlanConditionedDiffusionPolicy,
}
LOADERS = {
    "action": load_action_module,
    "action_diffusion": load_action_module,
    "dynamics": load_dynamics_module,
    "value": load_value_module,
    "autoencoder": load_autoencoder,
    "policy": load_policy,
}


@torch.no_grad()
def _output(name: str, module: torch.nn.Module) -> torch.Tensor:
    return OUTPUTS[name](module, _sample())


def _assert_same(name: str, a: torch.nn.Module, b: torch.nn.Module) -> None:
    assert type(a) is type(b)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa), name
    assert torch.equal(_output(name, a), _output(name, b)), name


def _trainer_record(name: str, module: torch.nn.Module) -> dict:
    """The config record the module's trainer writes into its checkpoints."""
    cfg = tiny_config()
    if name.startswith("action"):
        return action_trainer._arch_config(module.cfg, module.shapes)
    if name == "dynamics":
        return dyn_trainer.checkpoint_config(module, module.generator.cfg, cfg.autoencoder)
    if name == "value":
        return value_trainer.architecture_config(module.network.cfg, SHAPES.image_size, SHAPES.embedding_dim)
    if name == "autoencoder":
        return ae_trainer.checkpoint_config(module, cfg.autoencoder)
    return policy_trainer.architecture(module)


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_save_pretrained_round_trip_gives_identical_outputs(modules, name, tmp_path):
    module = modules[name]
    out = module.save_pretrained(tmp_path / name)
    assert out == tmp_path / name and is_pretrained_dir(out)
    assert sorted(p.name for p in out.iterdir()) == [CONFIG, WEIGHTS]
    doc = json.loads((out / CONFIG).read_text())
    assert doc["format"] == FORMAT and doc["class"] == type(module).__name__
    loaded = CLASSES[name].from_pretrained(out)
    assert not loaded.training
    _assert_same(name, module, loaded)
    _assert_same(name, module, LOADERS[name](out))  # the module's load_* reads it too


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_from_pretrained_reads_a_training_checkpoint_ema_weights(modules, name, tmp_path):
    module = modules[name]
    other = CLASSES[name].from_pretrained(module.save_pretrained(tmp_path / "copy"))
    _perturb(other, seed=99)  # the "model" weights differ from the EMA ones
    record = _trainer_record(name, module)
    step = CheckpointManager(tmp_path / "run" / "ckpt", config=record).save(
        5, {"ema": module, "model": other}
    )
    # a policy checkpoint records no runtime fields (DDIM steps): the caller's config gives them
    runtime = {"cfg": module.cfg} if name == "policy" else {}
    for path in (tmp_path / "run", tmp_path / "run" / "ckpt", step):
        _assert_same(name, module, CLASSES[name].from_pretrained(path, **runtime))
        _assert_same(name, module, LOADERS[name](path, **runtime))
    if name == "policy":
        assert CLASSES[name].from_pretrained(step).cfg.inference_steps == PolicyConfig().inference_steps


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_pretrained_config_has_the_trainers_record_layout(modules, name):
    """The network fields of a pretrained config are those of the checkpoint record its trainer writes."""
    module = modules[name]
    record, config = _trainer_record(name, module), module.pretrained_config()
    assert set(record) - {"tasks"} == set(config)
    for key, value in record.items():
        if isinstance(value, dict) and key in config:
            assert {k: config[key][k] for k in value} == value, key


def test_a_directory_that_is_neither_is_one_error_naming_it(tmp_path):
    bad = tmp_path / "not_a_module"
    bad.mkdir()
    (bad / "notes.txt").write_text("hello")
    for cls in CLASSES.values():
        with pytest.raises(CheckpointError, match=r"not_a_module.*neither a pretrained directory"):
            cls.from_pretrained(bad)
    with pytest.raises(CheckpointError, match=r"policy checkpoint .*missing.*no such directory"):
        PlanConditionedDiffusionPolicy.from_pretrained(tmp_path / "missing")


def test_truncated_or_edited_weights_are_one_error_naming_the_file(modules, tmp_path):
    out = modules["value"].save_pretrained(tmp_path / "value")
    weights = out / WEIGHTS
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"{WEIGHTS}: unreadable"):
        LIVValue.from_pretrained(out)
    edited = bytearray(data)
    edited[-3] ^= 0xFF  # one tensor byte
    weights.write_bytes(bytes(edited))
    with pytest.raises(CheckpointError, match=rf"{WEIGHTS}: damaged or edited"):
        LIVValue.from_pretrained(out)
    weights.unlink()
    with pytest.raises(CheckpointError, match=rf"value: pretrained directory without {WEIGHTS}"):
        LIVValue.from_pretrained(out)


def test_weights_of_another_config_and_another_module_are_refused(modules, tmp_path):
    out = modules["value"].save_pretrained(tmp_path / "value")
    with pytest.raises(CheckpointError, match=r"not a policy pretrained directory \(config keys"):
        PlanConditionedDiffusionPolicy.from_pretrained(out)
    doc = json.loads((out / CONFIG).read_text())
    doc["config"]["value"]["embed_dim"] = 32
    (out / CONFIG).write_text(json.dumps(doc))
    with pytest.raises(
        CheckpointError, match=rf"{WEIGHTS}: weights do not fit the model built from .*{CONFIG}"
    ):
        LIVValue.from_pretrained(out)
    (out / CONFIG).write_text("{not json")
    with pytest.raises(CheckpointError, match=rf"{CONFIG}: unreadable or corrupted"):
        LIVValue.from_pretrained(out)
    (out / CONFIG).write_text(json.dumps({"format": "other"}))
    with pytest.raises(CheckpointError, match="not a flip_rl pretrained config"):
        LIVValue.from_pretrained(out)


def test_an_action_module_loads_as_its_saved_variant(modules, tmp_path):
    out = modules["action_diffusion"].save_pretrained(tmp_path / "diffusion")
    assert isinstance(PretrainedActionModule.from_pretrained(out), FlowDiffusion)
    with pytest.raises(CheckpointError, match="holds a FlowDiffusion, not a FlowCVAE"):
        FlowCVAE.from_pretrained(out)


def test_policy_runtime_fields_come_from_the_callers_config(modules, tmp_path):
    policy = modules["policy"]
    out = policy.save_pretrained(tmp_path / "policy")
    assert PlanConditionedDiffusionPolicy.from_pretrained(out).cfg.inference_steps == 2  # as saved
    caller = PolicyConfig(variant="dp", hidden=64, inference_steps=5, gripper_levels=(-1.0, 1.0))
    loaded = PlanConditionedDiffusionPolicy.from_pretrained(out, cfg=caller)
    assert loaded.cfg.inference_steps == 5 and tuple(loaded.cfg.gripper_levels) == (-1.0, 1.0)
    assert loaded.cfg.variant == "fv" and loaded.cfg.hidden == 32  # the network fields are the saved ones
    assert loaded.language_encoder_name == "hashing"
    assert policy_trainer.policy_config_from_checkpoint(out, caller).inference_steps == 5


def test_save_pretrained_replaces_its_own_directory_but_nothing_else(modules, tmp_path):
    value = modules["value"]
    out = value.save_pretrained(tmp_path / "value")
    assert value.save_pretrained(out) == out  # a pretrained directory is replaced whole
    _assert_same("value", value, LIVValue.from_pretrained(out))
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    with pytest.raises(CheckpointError, match="busy: exists and is not a pretrained directory"):
        value.save_pretrained(busy)
    assert (busy / "keep.txt").read_text() == "x"


def test_load_world_model_reads_pretrained_directories(modules, tmp_path):
    for name in ("action", "dynamics", "value"):
        modules[name].save_pretrained(tmp_path / name)
    wm = load_world_model(tmp_path)
    for name in ("action", "dynamics", "value"):
        _assert_same(name, modules[name], getattr(wm, name))
