"""Device placement without a GPU: every trainer's training, validation and ``evaluate()`` on a stand-in
accelerator (the ``meta`` device, see ``device_guard.py``), where a missing ``.to(device)`` or a generator
of the wrong device fails as it would on CUDA; results come back on the CPU."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from flip_rl.config import load_config
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers import action as action_trainer
from flip_rl.trainers import autoencoder as ae_trainer
from flip_rl.trainers import dynamics as dyn_trainer
from flip_rl.trainers import value as value_trainer
from flip_rl.trainers.trainer import TrainConfig, Trainer, enable_tf32, resolve_amp_dtype, section_device

from .device_guard import DeviceMismatchError, assert_on_cpu, fake_accelerator
from .test_dynamics import OVERRIDES as DYNAMICS

ON_FAKE = ["device=meta", "annotate.horizon=4"]
ACTION = [
    "action.hidden=32",
    "action.enc_layers=1",
    "action.dec_layers=1",
    "action.heads=2",
    "action.val_batches=1",
    "action.eval_samples=2",
    "action.train.batch_size=4",
    "action.train.steps=2",
]
VALUE = [
    "value.conv_channels=[8,16,16]",
    "value.frame_dim=32",
    "value.embed_dim=16",
    "value.language_hidden=32",
    "value.val_batches=1",
    "value.clip_length=2",
    "value.train.steps=2",
    "value.train.batch_size=4",
]
QUIET = [f"{m}.train.logger=''" for m in ("autoencoder", "action", "dynamics", "value")]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    torch.set_num_threads(1)
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s",
        tasks=2,
        episodes_per_task=2,
        length=8,
        image_size=32,
        views=2,
        grid=4,
        horizon=4,
        history=2,
        future=4,
    )


def _cfg(*extra: list[str]):
    return load_config("tiny", ON_FAKE + QUIET + DYNAMICS + [o for e in extra for o in e])


def test_the_guard_catches_a_cpu_input_and_a_cpu_generator() -> None:
    with fake_accelerator() as acc:
        layer = nn.Linear(3, 2).to(acc.device)
        with pytest.raises(DeviceMismatchError, match="Linear.forward: input"):
            layer(torch.ones(4, 3))
        with pytest.raises(DeviceMismatchError, match="cpu generator drew a meta tensor"):
            torch.randn(2, generator=torch.Generator().manual_seed(0), device=acc.device)
        acc.reset()
        gen = torch.Generator(device=acc.device).manual_seed(0)
        out = layer(torch.randn(4, 3, generator=gen, device=acc.device))
        assert acc.ran_on_device()
        assert out.is_meta and out.cpu().shape == (4, 2) and float(out.sum()) == 0.0
        with pytest.raises(DeviceMismatchError, match="numpy"):
            out.numpy()
        nn.Linear(3, 2)(torch.ones(1, 3))
        assert not acc.ran_on_device()  # a CPU forward is seen
    assert torch.Generator().device.type == "cpu"  # restored


def test_autoencoder_trains_validates_fits_scale_and_evaluates_on_the_device(store, tmp_path) -> None:
    cfg = _cfg()
    with fake_accelerator() as acc:
        out = ae_trainer.train(cfg, store, tmp_path / "ae", progress=False)
        assert out["steps"] == cfg.autoencoder.train.steps and out["val_psnr"] is not None
        assert acc.ran_on_device()
        acc.reset()
        res = ae_trainer.evaluate(cfg, store, tmp_path / "ae", out_dir=tmp_path / "eval", frames=4)
        assert acc.ran_on_device()
    assert_on_cpu(res)
    assert (tmp_path / "eval" / "reconstructions.png").exists()


def test_pixel_autoencoder_prepares_on_the_device(store, tmp_path) -> None:
    cfg = _cfg(["autoencoder.kind=pixel"])
    with fake_accelerator():
        out = ae_trainer.train(cfg, store, tmp_path / "ae", progress=False)
    assert "val_psnr" in out


def test_dynamics_trains_validates_and_evaluates_on_the_device(store, tmp_path) -> None:
    cfg = _cfg(["dynamics.train.steps=2"])
    run = tmp_path / "run" / "dynamics"
    with fake_accelerator() as acc:
        out = dyn_trainer.train(cfg, store, run, progress=False)
        assert "psnr_mean" in out["val"] and acc.ran_on_device()
        acc.reset()
        res = dyn_trainer.evaluate(cfg, store, run, out_dir=tmp_path / "eval")
        assert acc.ran_on_device()
        module = dyn_trainer.load_dynamics_module(run, acc.device)
        scored = dyn_trainer.generate_and_score(module, store.sample(2, split="val"), 1)
    assert res["clips"] == cfg.dynamics.eval_clips
    assert_on_cpu(scored)


def test_dynamics_without_latent_cache_on_the_device(store, tmp_path) -> None:
    cfg = _cfg(["dynamics.train.steps=1", "dynamics.cache_latents=false", "dynamics.eval_clips=2"])
    with fake_accelerator() as acc:
        out = dyn_trainer.train(cfg, store, tmp_path / "run" / "dynamics", progress=False)
        assert acc.ran_on_device()
    assert out["steps"] == 1


@pytest.mark.parametrize("variant", ["cvae", "diffusion"])
def test_action_trains_validates_and_evaluates_on_the_device(store, tmp_path, variant: str) -> None:
    cfg = _cfg(ACTION, [f"action.variant={variant}", "action.diffusion_inference_steps=2"])
    with fake_accelerator() as acc:
        out = action_trainer.train(cfg, store, tmp_path / "run", progress=False)
        assert "ade_moving" in out["val"] and acc.ran_on_device()
        acc.reset()
        res = action_trainer.evaluate(cfg, store, tmp_path / "run", out_dir=tmp_path / "eval")
        assert acc.ran_on_device()
    assert Path(res["flows_png"]).exists()


def test_value_trains_validates_and_evaluates_on_the_device(store, tmp_path) -> None:
    cfg = _cfg(VALUE)
    with fake_accelerator() as acc:
        out = value_trainer.train(cfg, store, tmp_path / "run")
        assert "loss" in out["val"] and acc.ran_on_device()
        acc.reset()
        res = value_trainer.evaluate(cfg, store, tmp_path / "run", out_dir=tmp_path / "eval")
        assert acc.ran_on_device()
    assert_on_cpu(res)
    assert (tmp_path / "eval" / "value_curves.png").exists()


POLICY = [
    "policy.hidden=32",
    "policy.depth=1",
    "policy.heads=2",
    "policy.inference_steps=2",
    "policy.eval_steps_sweep=[2]",
    "policy.eval_batches=1",
    "policy.train.steps=2",
    "policy.train.batch_size=4",
    "policy.train.logger=''",
]


def test_policy_trains_validates_and_evaluates_on_the_device(store, tmp_path) -> None:
    from flip_rl.trainers import policy as policy_trainer

    cfg = _cfg(POLICY)
    with fake_accelerator() as acc:
        out = policy_trainer.train(cfg, store, str(tmp_path / "policy"), progress=False)
        assert "action_mse" in out["val"] and acc.ran_on_device()
        acc.reset()
        res = policy_trainer.evaluate(cfg, store, str(tmp_path / "policy" / "ckpt"))
        assert acc.ran_on_device()
    assert_on_cpu(res)


def test_a_planning_step_runs_on_the_device(store, tmp_path) -> None:
    from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
    from flip_rl.planners.beam_search import BeamSearchPlanner
    from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env

    overrides = ACTION + VALUE + ["dynamics.train.steps=1", "planner.num_inference_steps=2"]
    cpu = load_config("tiny", QUIET + DYNAMICS + overrides + ["annotate.horizon=4"])
    run = tmp_path / "run"
    action_trainer.train(cpu, store, run / "action", progress=False)
    dyn_trainer.train(cpu, store, run / "dynamics", progress=False)
    value_trainer.train(cpu, store, run / "value")
    pc = dataclasses.replace(cpu.planner, beams=2, candidates=2, steps=1)
    with fake_accelerator() as acc:
        wm = load_world_model(run, pc, acc.device)
        env = make_world_model_env(wm, WorldShapes(2, 2, 32, 4, 16, 16), seed=0)
        obs = store.sample(1, split="val").select(HISTORY_PIXELS, LANGUAGE_EMBEDDING)
        start = env.reset(obs.to(env.device))
        acc.reset()
        BeamSearchPlanner(env, pc)(start.clone())
        assert acc.ran_on_device()


def test_evaluate_follows_the_run_device() -> None:
    cfg = load_config("tiny", ["device=cuda"])
    for section in (cfg.autoencoder, cfg.action, cfg.dynamics, cfg.value):
        assert section_device(cfg, section.train) == "cuda"
    cfg = load_config("tiny", ["autoencoder.train.device=cuda:1"])
    assert section_device(cfg, cfg.autoencoder.train) == "cuda:1"
    assert section_device(cfg, cfg.value.train) == "cpu"


@pytest.mark.parametrize(
    ("name", "dtype"),
    [("none", None), (None, None), ("fp32", None), ("bf16", torch.bfloat16), ("bfloat16", torch.bfloat16)]
    + [("fp16", torch.float16), ("float16", torch.float16), ("BF16", torch.bfloat16)],
)
def test_amp_dtype_spellings(name, dtype) -> None:
    assert resolve_amp_dtype(name) is dtype


def test_unknown_amp_dtype_is_an_error(tmp_path) -> None:
    with pytest.raises(ValueError, match="amp_dtype='half8'"):
        Trainer(
            "m", nn.Linear(2, 1), nn.Linear(2, 1), lambda n: None, TrainConfig(amp_dtype="half8"), tmp_path
        )


class _Regression(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: TensorDict) -> TensorDict:
        err = (self.model(batch["x"]) - batch["y"]).pow(2).mean()
        return TensorDict({"loss_mse": err}, [])


def _batch(n: int) -> TensorDict:
    x = torch.randn(n, 3)
    return TensorDict({"x": x, "y": x.sum(-1, keepdim=True)}, [n])


def _trainer(tmp_path: Path, steps: int, **kw) -> Trainer:
    model = nn.Linear(3, 1)
    cfg = TrainConfig(steps=steps, batch_size=8, lr=1e-2, ema_decay=0.5, ckpt_every=4, logger="", **kw)
    return Trainer("reg", model, _Regression(model), _batch, cfg, tmp_path, progress=False)


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_autocast_runs_and_fp16_uses_a_grad_scaler(tmp_path, amp: str) -> None:
    trainer = _trainer(tmp_path, 3, amp_dtype=amp)
    out = trainer.train()
    assert out["steps"] == 3 and trainer.scaler.is_enabled() == (amp == "fp16")
    assert _trainer(tmp_path, 4, amp_dtype=amp).train()["steps_this_run"] == 1  # resumes (scaler state)


def test_resume_keeps_the_ema_average(tmp_path) -> None:
    first = _trainer(tmp_path, 6)
    first.train()
    assert int(first.ema.n_averaged) == 6
    ema_before = first.ema.module.weight.detach().clone()
    second = _trainer(tmp_path, 7)
    assert second.resume() and int(second.ema.n_averaged) == 6
    torch.testing.assert_close(second.ema.module.weight, ema_before)
    second.train()
    assert int(second.ema.n_averaged) == 7
    # one more EMA update (decay 0.5) from the restored average, not a restart from the current weights
    expected = 0.5 * ema_before + 0.5 * second.model.weight.detach()
    torch.testing.assert_close(second.ema.module.weight, expected)


def test_tf32_on_cuda_keeps_the_matmul_precision_readable() -> None:
    before = torch.get_float32_matmul_precision(), torch.backends.cudnn.allow_tf32
    try:
        enable_tf32(torch.device("cpu"))
        assert torch.get_float32_matmul_precision() == before[0]
        enable_tf32(torch.device("cuda"))  # only sets flags: runs on a CPU build too
        assert torch.get_float32_matmul_precision() == "high" and torch.backends.cuda.matmul.allow_tf32
    finally:
        torch.set_float32_matmul_precision(before[0])
        torch.backends.cudnn.allow_tf32 = before[1]


@pytest.mark.slow
def test_the_paper_preset_runs_every_trainer_and_a_plan_step_on_the_device(tmp_path) -> None:
    """preset=paper shapes and widths (CVAE-B, DiT-B, 128 px, history 16, L 16, 23×23 points) at batch 2."""
    from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING
    from flip_rl.planners.beam_search import BeamSearchPlanner
    from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env
    from flip_rl.trainers import policy as policy_trainer

    store = write_synthetic_store(
        tmp_path / "store",
        tasks=2,
        episodes_per_task=2,
        length=20,
        image_size=128,
        views=2,
        grid=23,
        horizon=16,
        history=16,
        future=16,
        language_encoder="hash:384",
    )
    trainers = {
        "autoencoder": ae_trainer,
        "action": action_trainer,
        "dynamics": dyn_trainer,
        "value": value_trainer,
        "policy": policy_trainer,
    }
    overrides = ["device=meta", "dynamics.eval_clips=2", "dynamics.eval_batch=2"]
    overrides += [f"{m}.val_batches=1" for m in ("autoencoder", "action", "value")] + [
        "policy.eval_batches=1"
    ]
    for m in trainers:
        overrides += [f"{m}.train.{k}" for k in ("device=meta", "steps=1", "batch_size=2", "logger=''")]
    cfg = load_config("paper", overrides)
    run = tmp_path / "run"
    with fake_accelerator() as acc:
        for name, trainer in trainers.items():
            kwargs = {} if name == "value" else {"progress": False}
            trainer.train(cfg, store, str(run / name), **kwargs)
            trainer.evaluate(cfg, store, str(run / name / "ckpt"), out_dir=str(run / name / "eval"))
            assert acc.ran_on_device(), name
        # autocast has no meta device: the paper planner's bf16 is checked by benchmarks/gpu_check.py
        pc = dataclasses.replace(cfg.planner, beams=4, candidates=4, steps=1, amp_dtype="none")
        env = make_world_model_env(
            load_world_model(run, pc, acc.device), WorldShapes(16, 2, 128, 16, 529, 384)
        )
        obs = store.sample(1, split="val").select(HISTORY_PIXELS, LANGUAGE_EMBEDDING)
        acc.reset()
        BeamSearchPlanner(env, pc)(env.reset(obs.to(env.device)))
        assert acc.ran_on_device()
