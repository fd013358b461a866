"""Training samples per second of every trainer, and its clip sampler's rate against that consumption.

    OMP_NUM_THREADS=1 nice python benchmarks/trainer_rates.py --synthetic                   # tiny shapes, all five
    OMP_NUM_THREADS=1 nice python benchmarks/trainer_rates.py --store RUN                   # tiny, a recipe run's store
    OMP_NUM_THREADS=1 nice python benchmarks/trainer_rates.py --synthetic --preset paper --trainers policy dynamics --batch-scale 0.0625 --steps 1 --warmup 1 --episodes-per-task 2 --length 8

For each trainer (autoencoder, action, dynamics, value, policy) the model, loss and batch sampler are built
as its ``flip_rl.trainers.<name>.train`` builds them (the same builder functions, the same sampler call),
and a :class:`~flip_rl.trainers.trainer.Trainer` (no logger, checkpoints never written) runs its own
``train_step``: one step is ``sample_batch(B)`` then ``Trainer.train_step`` (what ``Trainer.train`` does per
step, validation and checkpoints left out). The trainer rate is optimizer steps × B / wall seconds of a window
of ``--steps`` steps, after ``--warmup`` untimed steps; the sampler rate is B × calls / wall seconds of a
window of sampler calls alone (at least ``--sampler-seconds`` each), on the same batch shape. Each is the
median (and min-max) of ``--windows`` windows. ratio = sampler rate / trainer rate; the target is >= 10
(the sampler then takes under a tenth of a step).

What each trainer samples: autoencoder ``sample_frames`` (frames drawn from ``ClipStore.sample`` clips);
action ``ClipStore.sample``; dynamics ``LatentClipCache.sample`` when ``dynamics.cache_latents`` (the presets'
setting; the cache's one-off build time is printed), else ``ClipStore.sample`` with the encode inside the
loss (and so inside the trainer's time); value ``LIVSubtrajectorySampler.sample``; policy ``ClipStore.sample``
over its labelled episodes. The dynamics autoencoder is untrained (the step time does not depend on weights).

Data: ``--synthetic`` writes a moving-square store (``write_synthetic_store``) at the preset's image size,
views, grid, flow horizon and history into a temporary folder (``--episodes-per-task``, ``--length``);
``--store`` takes a clip store or a recipe run directory (its ``store/``), opened for the preset's shapes.
``--batch-scale`` multiplies every preset batch (rounded, at least 1): the table's batch column is the one
measured, and a scaled run says so; nothing is extrapolated to the preset's batch. Overrides
(``key=value``) apply to the preset; ``device`` is forced to ``--device`` (default cpu).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from flip_rl.config import FlipConfig, TrainConfig, load_config
from flip_rl.data.spec import DataSpec
from flip_rl.testing.benchmark_args import resolve_store
from flip_rl.trainers.trainer import Trainer

TRAINERS = ("autoencoder", "action", "dynamics", "value", "policy")
TARGET_RATIO = 10.0


@dataclasses.dataclass
class Case:
    """One trainer ready to step: its model, loss module, batch sampler ``sample(B) -> TensorDict`` and
    training settings, plus what the sampler is (``sampler_name``) and notes for the table."""

    name: str
    model: nn.Module
    loss: nn.Module
    sample: Callable[[int], TensorDictBase]
    tcfg: TrainConfig
    sampler_name: str
    notes: list[str] = dataclasses.field(default_factory=list)


def spread(values: Sequence[float]) -> tuple[float, float, float]:
    """(median, min, max) of a non-empty sequence of rates (samples/s)."""
    if not values:
        raise ValueError("spread of no values")
    return statistics.median(values), min(values), max(values)


def scaled_batch(batch: int, scale: float) -> int:
    """``batch × scale`` rounded to the nearest integer, at least 1."""
    return max(1, round(batch * scale))


def ratio_verdict(
    sampler_rate: float, trainer_rate: float, target: float = TARGET_RATIO
) -> tuple[float, str]:
    """(sampler rate / trainer rate, "ok" or "below 10×"): both in samples/s."""
    ratio = sampler_rate / trainer_rate if trainer_rate > 0 else float("inf")
    return ratio, "ok" if ratio >= target else f"below {target:g}×"


def machine_line() -> str:
    """CPU model, cores, torch version and threads of this process, in one line."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    except OSError:
        pass
    return (
        f"{model}, {os.cpu_count()} cores visible, {platform.system()} {platform.machine()}, "
        f"Python {platform.python_version()}, torch {torch.__version__}, torch threads {torch.get_num_threads()}"
    )


def time_windows(run: Callable[[], int], windows: int, min_seconds: float = 0.0) -> list[float]:
    """Rates (units/s) of ``windows`` windows; ``run()`` does some work and returns how many units it did.

    A window repeats ``run`` until ``min_seconds`` wall seconds have passed (at least once)."""
    rates = []
    for _ in range(windows):
        units, t0 = 0, time.perf_counter()
        while True:
            units += run()
            elapsed = time.perf_counter() - t0
            if elapsed >= min_seconds:
                break
        rates.append(units / elapsed)
    return rates


# -- the trainers' models, losses and samplers -------------------------------------------------------------


def _train_cfg(tcfg: TrainConfig, batch: int, device: str) -> TrainConfig:
    return dataclasses.replace(tcfg, batch_size=batch, device=device, logger="", compile=False)


def autoencoder_case(cfg: FlipConfig, store: Any, batch: int, device: str) -> Case:
    """As :func:`flip_rl.trainers.autoencoder.train` (``kl``): AutoencoderLoss, frames from ``sample_frames``."""
    from flip_rl.modules.autoencoder import LatentAutoencoder
    from flip_rl.objectives.autoencoder import FRAMES, AutoencoderLoss
    from flip_rl.trainers.autoencoder import sample_frames

    acfg = cfg.autoencoder
    if acfg.kind != "kl":
        raise ValueError(f"autoencoder.kind={acfg.kind!r}: nothing to train")
    ae = LatentAutoencoder(acfg, DataSpec.from_store(store, history=cfg.data.history).image_size)
    gen = torch.Generator().manual_seed(cfg.seed)

    def sample(n: int) -> TensorDictBase:
        return TensorDict({FRAMES: sample_frames(store, n, "train", gen)}, batch_size=[n])

    return Case(
        "autoencoder",
        ae,
        AutoencoderLoss(ae, acfg.kl_weight),
        sample,
        _train_cfg(acfg.train, batch, device),
        "sample_frames",
    )


def action_case(cfg: FlipConfig, store: Any, batch: int, device: str) -> Case:
    """As :func:`flip_rl.trainers.action.train`: ``make_action_module`` / ``make_action_loss``, ``store.sample``."""
    from flip_rl.modules.action import make_action_module
    from flip_rl.objectives.action import make_action_loss
    from flip_rl.trainers.action import action_shapes

    acfg = cfg.action
    shapes = action_shapes(DataSpec.from_store(store, history=getattr(store, "history", cfg.data.history)))
    torch.manual_seed(acfg.train.seed)
    module = make_action_module(acfg, shapes)
    return Case(
        "action",
        module,
        make_action_loss(module),
        lambda n: store.sample(n, split="train"),
        _train_cfg(acfg.train, batch, device),
        "ClipStore.sample",
    )


def dynamics_case(cfg: FlipConfig, store: Any, batch: int, device: str) -> Case:
    """As :func:`flip_rl.trainers.dynamics.train` with an untrained autoencoder of the config's layout:
    ``build_dynamics_module`` / ``DynamicsLoss``; ``LatentClipCache.sample`` with ``cache_latents``."""
    from flip_rl.modules.autoencoder import LatentAutoencoder
    from flip_rl.objectives.dynamics import DynamicsLoss
    from flip_rl.trainers.dynamics import LatentClipCache, build_dynamics_module

    dcfg = cfg.dynamics
    spec = DataSpec.from_store(store, history=cfg.data.history)
    torch.manual_seed(cfg.seed)
    ae = LatentAutoencoder(cfg.autoencoder, spec.image_size).eval()
    module = build_dynamics_module(dcfg, ae, dataclasses.asdict(spec))
    gen = torch.Generator().manual_seed(cfg.seed)
    notes = ["untrained autoencoder"]
    if dcfg.cache_latents:
        ae.to(device)
        t0 = time.perf_counter()
        cache = LatentClipCache(store, ae, "train", spec.history, spec.horizon, progress=False)
        build = time.perf_counter() - t0
        notes.append(
            f"latent cache built once: {len(cache)} frames in {build:.1f} s "
            f"({len(cache) / build:.1f} frames/s), {cache.nbytes / 2**20:.1f} MiB"
        )

        def sample(n: int) -> TensorDictBase:
            return cache.sample(n, gen)

        name = "LatentClipCache.sample"
    else:

        def sample(n: int) -> TensorDictBase:
            return store.sample(n, split="train", generator=gen)

        name = "ClipStore.sample (encode in the loss)"
    return Case(
        "dynamics",
        module,
        DynamicsLoss(module, dcfg),
        sample,
        _train_cfg(dcfg.train, batch, device),
        name,
        notes,
    )


def value_case(cfg: FlipConfig, store: Any, batch: int, device: str) -> Case:
    """As :func:`flip_rl.trainers.value.train`: ``build_value_module`` / ``LIVLoss``, LIVSubtrajectorySampler."""
    from flip_rl.data.value_samples import LIVSubtrajectorySampler
    from flip_rl.modules.value import build_value_module
    from flip_rl.objectives.value import LIVLoss

    vcfg = cfg.value
    spec = DataSpec.from_store(store, history=cfg.data.history, flows=False)
    module = build_value_module(vcfg, spec.image_size, spec.embedding_dim)
    sampler = LIVSubtrajectorySampler(store, "train", vcfg, seed=vcfg.train.seed)
    return Case(
        "value",
        module,
        LIVLoss(module, vcfg),
        sampler.sample,
        _train_cfg(vcfg.train, batch, device),
        "LIVSubtrajectorySampler.sample",
    )


def policy_case(cfg: FlipConfig, store: Any, batch: int, device: str) -> Case:
    """As :func:`flip_rl.trainers.policy.train`: the policy, its normalisers fit to the labelled episodes,
    ``PolicyDiffusionLoss``, ``store.sample`` over those episodes. A store with fewer action-labelled
    training episodes per task than ``policy.labelled_episodes_per_task`` uses all of them (noted)."""
    from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
    from flip_rl.objectives.policy import PolicyDiffusionLoss
    from flip_rl.trainers.policy import labelled_episodes, set_normalizer_stats

    torch.manual_seed(cfg.seed)
    ta = getattr(store, "action_horizon", cfg.policy.action_horizon)
    spec = DataSpec.from_store(store, history=getattr(store, "history", cfg.data.history))
    policy = PlanConditionedDiffusionPolicy(cfg.policy, PolicyDims.from_spec(spec, ta))
    notes = []
    per_task = cfg.policy.labelled_episodes_per_task
    fewest = min((len(v) for v in (labelled_episodes(store, 0) or {}).values()), default=0)
    if per_task > fewest:
        notes.append(f"labelled_episodes_per_task {per_task} > the store's {fewest}: all used")
        per_task = 0
    labelled = labelled_episodes(store, per_task)
    ids = None if labelled is None else sorted(i for task_ids in labelled.values() for i in task_ids)
    if ids is not None and ids == sorted(store.episode_ids("train")):
        ids = None
    set_normalizer_stats(policy, store, "train", ids)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + 1)

    def sample(n: int) -> TensorDictBase:
        if ids is None:
            return store.sample(n, split="train", generator=gen)
        return store.sample(n, split="train", generator=gen, episodes=ids)

    return Case(
        "policy",
        policy,
        PolicyDiffusionLoss(policy),
        sample,
        _train_cfg(cfg.policy.train, batch, device),
        "ClipStore.sample",
        notes,
    )


BUILDERS: dict[str, Callable[[FlipConfig, Any, int, str], Case]] = {
    "autoencoder": autoencoder_case,
    "action": action_case,
    "dynamics": dynamics_case,
    "value": value_case,
    "policy": policy_case,
}


def preset_batch(cfg: FlipConfig, name: str) -> int:
    """The batch size of trainer ``name`` in ``cfg``."""
    return int(getattr(cfg, name).train.batch_size)


def measure(case: Case, run_dir: Path, windows: int, steps: int, warmup: int, sampler_seconds: float) -> dict:
    """Trainer and sampler rates (samples/s per window) of one case; the Trainer writes nothing to ``run_dir``."""
    trainer = Trainer(case.name, case.model, case.loss, case.sample, case.tcfg, run_dir, progress=False)
    b = trainer.local_batch_size

    def step() -> int:
        trainer.train_step(case.sample(b))  # Trainer.train's step: sample, then train_step
        trainer.step += 1
        return b

    def draw() -> int:
        case.sample(b)
        return b

    for _ in range(warmup):
        step()
    draw()
    train_rates = time_windows(lambda: sum(step() for _ in range(steps)), windows)
    sampler_rates = time_windows(draw, windows, sampler_seconds)
    return {"batch": b, "train": train_rates, "sampler": sampler_rates}


def make_synthetic(cfg: FlipConfig, path: Path, episodes_per_task: int, length: int) -> Any:
    """A moving-square store at ``cfg``'s shapes (2 tasks, 1 val episode per task), opened for them."""
    from flip_rl.testing.stores import write_synthetic_store

    return write_synthetic_store(
        path,
        tasks=2,
        episodes_per_task=episodes_per_task,
        length=length,
        image_size=cfg.env.image_size,
        views=len(cfg.env.views),
        grid=cfg.annotate.grid,
        horizon=cfg.annotate.horizon,
        history=cfg.data.history,
        future=cfg.annotate.horizon,
        action_horizon=cfg.policy.action_horizon,
    )


def fmt_rate(x: float) -> str:
    return f"{x:.3g}" if x < 100 else f"{x:.0f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--store", help="a clip store, or a recipe run directory RUN (uses RUN/store)")
    src.add_argument(
        "--synthetic", action="store_true", help="write a moving-square store at the preset's shapes"
    )
    p.add_argument("--preset", default="tiny", help="config preset whose shapes and batches are measured")
    p.add_argument("--trainers", nargs="+", default=list(TRAINERS), choices=TRAINERS)
    p.add_argument(
        "--batch-scale", type=float, default=1.0, help="multiply every preset batch (said in the table)"
    )
    p.add_argument("--windows", type=int, default=5, help="timed windows per rate (median, min-max)")
    p.add_argument("--steps", type=int, default=5, help="optimizer steps per trainer window")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps before the trainer windows")
    p.add_argument(
        "--sampler-seconds", type=float, default=0.5, help="least wall seconds of a sampler window"
    )
    p.add_argument(
        "--episodes-per-task", type=int, default=4, help="--synthetic: episodes per task (2 tasks)"
    )
    p.add_argument("--length", type=int, default=40, help="--synthetic: frames per episode (+0..3)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("overrides", nargs="*", default=[], help="config key=value overrides of the preset")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.windows < 1 or args.steps < 1 or args.warmup < 0 or args.batch_scale <= 0:
        p.error("--windows and --steps >= 1, --warmup >= 0, --batch-scale > 0")
    store_path = None if args.synthetic else resolve_store(p, args.store)
    cfg = load_config(args.preset, [*args.overrides, f"device={args.device}"])
    load0 = os.getloadavg()
    started = dt.datetime.now(dt.UTC)
    print(f"[rates] {started:%Y-%m-%d %H:%M} UTC; {machine_line()}; load {load0[0]:.2f}", flush=True)
    rows, notes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        if args.synthetic:
            t0 = time.perf_counter()
            store = make_synthetic(cfg, Path(tmp) / "store", args.episodes_per_task, args.length)
            data = (
                f"synthetic store (write_synthetic_store: 2 tasks × {args.episodes_per_task} episodes × "
                f"{args.length}-{args.length + 3} frames, {store.num_frames('train')} train frames, "
                f"written in {time.perf_counter() - t0:.1f} s)"
            )
        else:
            from flip_rl.data.store import open_store

            store = open_store(store_path, cfg)
            data = f"store `{args.store}` ({store.num_frames('train')} train frames)"
        shapes = (
            f"{cfg.env.image_size} px, {len(cfg.env.views)} views, grid {cfg.annotate.grid}, "
            f"horizon {cfg.annotate.horizon}, history {cfg.data.history}"
        )
        print(f"[rates] preset {args.preset} ({shapes}); {data}", flush=True)
        for name in args.trainers:
            batch = scaled_batch(preset_batch(cfg, name), args.batch_scale)
            t0 = time.perf_counter()
            case = BUILDERS[name](cfg, store, batch, args.device)
            res = measure(case, Path(tmp) / name, args.windows, args.steps, args.warmup, args.sampler_seconds)
            tr, sr = spread(res["train"]), spread(res["sampler"])
            ratio, verdict = ratio_verdict(sr[0], tr[0])
            rows.append(
                (name, res["batch"], preset_batch(cfg, name), tr, case.sampler_name, sr, ratio, verdict)
            )
            notes += [f"{name}: {n}" for n in case.notes]
            print(
                f"[rates] {name}: batch {res['batch']}, trainer {fmt_rate(tr[0])} samples/s, "
                f"sampler {fmt_rate(sr[0])} samples/s, ratio {ratio:.1f} ({verdict}); "
                f"{time.perf_counter() - t0:.0f} s",
                flush=True,
            )
            del case
    load1 = os.getloadavg()
    scale = "" if args.batch_scale == 1 else f" (batch scaled ×{args.batch_scale:g} from the preset's)"
    print()
    print(f"preset {args.preset}{scale}: {shapes}; {data}")
    print(
        f"{args.windows} windows of {args.steps} optimizer steps after {args.warmup} warm-up steps (trainer); "
        f"{args.windows} windows of >= {args.sampler_seconds:g} s of sampler calls; device {args.device}"
    )
    print(f"machine: {machine_line()}")
    print(f"load average (1 min) before {load0[0]:.2f}, after {load1[0]:.2f}")
    print()
    print(
        "| trainer | preset | batch | trainer samples/s (median, min-max) | sampler | sampler samples/s "
        "(median, min-max) | ratio | ≥ 10× |"
    )
    print("|---|---|---:|---:|---|---:|---:|---|")
    for name, b, b0, tr, sname, sr, ratio, verdict in rows:
        batch = f"{b}" if b == b0 else f"{b} (preset {b0})"
        print(
            f"| {name} | {args.preset} | {batch} | {fmt_rate(tr[0])} ({fmt_rate(tr[1])}-{fmt_rate(tr[2])}) "
            f"| `{sname}` | {fmt_rate(sr[0])} ({fmt_rate(sr[1])}-{fmt_rate(sr[2])}) | {ratio:.1f} | {verdict} |"
        )
    for n in notes:
        print(f"- {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
