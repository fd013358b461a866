"""Dynamics training-step time with latents encoded every step vs read from :class:`LatentClipCache`.

    OMP_NUM_THREADS=1 python benchmarks/dynamics_latent_cache.py            # tiny preset, CPU, < 1 min
    python benchmarks/dynamics_latent_cache.py --preset paper --device cuda --steps 20

One run times both on the same module and synthetic store (``write_synthetic_store`` at the preset's
image size, views, grid, history and flow horizon): a step is sample batch → DynamicsLoss → backward →
AdamW step, wall seconds, the device synchronised; ``encode`` is the part of an on-the-fly step spent in
the frozen autoencoder. Also prints the one-off cache build time and the cache's size, and the size it
would reach on the preset's data at ``--frames`` frames (default 150,000: LIBERO-10's 500 demos at ~300
steps; benchmarks/results/annotate.md). Untrained weights: the timing does not depend on them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDictBase

from flip_rl.config import load_config
from flip_rl.data.schema import FUTURE_PIXELS, HISTORY_PIXELS
from flip_rl.modules.autoencoder import LatentAutoencoder
from flip_rl.objectives.dynamics import DynamicsLoss
from flip_rl.testing.stores import write_synthetic_store
from flip_rl.trainers import dynamics as dyn_trainer


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(
    sample: Callable[[], TensorDictBase],
    loss: DynamicsLoss,
    opt: torch.optim.Optimizer,
    device: torch.device,
    steps: int,
    warmup: int,
) -> list[float]:
    """Wall seconds of each of ``steps`` training steps (after ``warmup`` untimed ones)."""
    out = []
    for i in range(warmup + steps):
        _sync(device)
        t0 = time.perf_counter()
        batch = sample().to(device)
        losses = loss(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        _sync(device)
        if i >= warmup:
            out.append(time.perf_counter() - t0)
    return out


def time_encode(ae: LatentAutoencoder, batch: TensorDictBase, horizon: int, device: torch.device) -> float:
    """Wall seconds to encode one batch's history and future frames (what an on-the-fly step encodes)."""
    hist, fut = batch.get(HISTORY_PIXELS).to(device), batch.get(FUTURE_PIXELS)[:, :horizon].to(device)
    _sync(device)
    t0 = time.perf_counter()
    ae.encode_frames(hist)
    ae.encode_frames(fut)
    _sync(device)
    return time.perf_counter() - t0


def cache_bytes_per_frame(cfg) -> int:
    """Latent-cache bytes per store frame for a config: V × C × h' × w' × 4 (float32)."""
    down = 2 ** (len(cfg.autoencoder.block_out_channels) - 1) if cfg.autoencoder.kind != "pixel" else 1
    channels = cfg.autoencoder.latent_channels if cfg.autoencoder.kind != "pixel" else 3
    side = cfg.env.image_size // down
    return len(cfg.env.views) * channels * side * side * 4


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=8, help="timed steps per mode")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--batch", type=int, default=None, help="default: the preset's dynamics batch")
    p.add_argument("--episodes-per-task", type=int, default=3, help="synthetic store size (2 tasks)")
    p.add_argument("--frames", type=int, default=150_000, help="store frames for the size estimate")
    p.add_argument("--threads", type=int, default=1, help="torch threads on the CPU (0 = torch's default)")
    p.add_argument("overrides", nargs="*", help="config key=value overrides")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.preset, [f"dynamics.train.device={args.device}", *args.overrides])
    device = torch.device(args.device)
    dcfg = cfg.dynamics
    batch = args.batch or dcfg.train.batch_size
    size, views, horizon, history = (
        cfg.env.image_size,
        len(cfg.env.views),
        cfg.annotate.horizon,
        cfg.data.history,
    )
    with tempfile.TemporaryDirectory() as tmp:
        store = write_synthetic_store(
            Path(tmp) / "store",
            episodes_per_task=args.episodes_per_task,
            length=24,
            image_size=size,
            views=views,
            grid=cfg.annotate.grid,
            horizon=horizon,
            history=history,
            future=horizon,
        )
        torch.manual_seed(0)
        ae = LatentAutoencoder(cfg.autoencoder, size).to(device).eval()
        shapes = {"image_size": size, "views": views, "history": history, "horizon": horizon}
        shapes["embedding_dim"] = int(torch.as_tensor(store.language_table).shape[-1])
        module = dyn_trainer.build_dynamics_module(dcfg, ae, shapes).to(device)
        module.train()
        loss = DynamicsLoss(module, dcfg).to(device)
        params = [q for q in module.parameters() if q.requires_grad]

        _sync(device)
        t0 = time.perf_counter()
        cache = dyn_trainer.LatentClipCache(store, ae, "train", history, horizon, progress=False)
        build = time.perf_counter() - t0

        results = {}
        for name, sample in (
            ("on the fly", lambda g=torch.Generator().manual_seed(0): store.sample(batch, "train", g)),
            ("cached", lambda g=torch.Generator().manual_seed(0): cache.sample(batch, g)),
        ):
            opt = torch.optim.AdamW(params, lr=dcfg.train.lr)
            results[name] = time_steps(sample, loss, opt, device, args.steps, args.warmup)
        enc = [
            time_encode(ae, store.sample(batch, "train", torch.Generator().manual_seed(i)), horizon, device)
            for i in range(3)
        ]
    per_step_frames = batch * (history + horizon) * views
    print(
        f"preset={args.preset} device={device} batch={batch} history={history} horizon={horizon} views={views}"
    )
    print(f"store: {len(cache)} train frames; {per_step_frames} frames encoded per on-the-fly step")
    for name, times in results.items():
        med = statistics.median(times)
        print(
            f"step ({name:>10}): median {med * 1e3:8.1f} ms  min {min(times) * 1e3:8.1f} ms  ({len(times)} steps)"
        )
    fly, cached = statistics.median(results["on the fly"]), statistics.median(results["cached"])
    print(
        f"speed-up: {fly / cached:.2f}x; encode part of an on-the-fly step: {statistics.median(enc) * 1e3:.1f} ms"
    )
    print(
        f"cache: built in {build:.2f} s, {cache.nbytes / 2**20:.2f} MiB ({cache.nbytes // len(cache)} B/frame)"
    )
    for preset in dict.fromkeys([args.preset, "paper"]):
        pc = load_config(preset)
        per_frame = cache_bytes_per_frame(pc)
        flow = len(pc.env.views) * pc.annotate.horizon * pc.annotate.grid**2 * (2 * 4 + 1)
        print(
            f"{preset} preset at {args.frames} frames: cache {per_frame * args.frames / 2**30:.2f} GiB "
            f"({per_frame} B/frame = {len(pc.env.views)} views × {per_frame // len(pc.env.views) // 4} "
            f"float32); flows + visibility, read from the store per batch, not held: {flow * args.frames / 2**30:.1f} GiB"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
