"""Policy training and acting speed per observation encoder, measured side by side in one process.

    python benchmarks/policy_speed.py                       # 64 px, two views, history 2, the tiny widths
    python benchmarks/policy_speed.py --image-size 128 --batch 64 --repeats 7

For each encoder setting: training samples per second (forward + backward + AdamW on synthetic samples of
the LIBERO store's shapes) and milliseconds per action chunk (DDIM ``--ddim`` steps, batch 1), as the
median (and min-max) of ``--repeats`` timed rounds after a warm-up round. Ratios are the figures to quote.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

from flip_rl.config import PolicyConfig
from flip_rl.modules.policy import PlanConditionedDiffusionPolicy, PolicyDims
from flip_rl.objectives.policy import PolicyDiffusionLoss
from flip_rl.testing.samples import make_synthetic_sample

SETTINGS = {
    "patch 2x2, transformer (before)": dict(
        image_encoder="patch", global_condition=False, denoiser="transformer"
    ),
    "keypoints + global condition": dict(
        image_encoder="keypoints", global_condition=True, denoiser="transformer"
    ),
    "patch 2x2, U-Net (default)": dict(image_encoder="patch", denoiser="unet"),
}


def _time(fn, repeats: int) -> list[float]:
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--history", type=int, default=2)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps-per-round", type=int, default=5)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--ddim", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    td = make_synthetic_sample(
        args.batch,
        history=args.history,
        horizon=8,
        views=args.views,
        image_size=args.image_size,
        grid=8,
        embedding_dim=384,
        proprio_dim=15,
        action_horizon=16,
    )
    print(
        f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; torch threads {args.threads}"
    )
    print(f"{'encoder':32s} {'train samples/s':>22s} {'ms per chunk':>20s} {'params':>8s}")
    base = None
    for name, extra in SETTINGS.items():
        policy = PlanConditionedDiffusionPolicy(
            PolicyConfig(variant="dp", **extra), PolicyDims.from_sample(td)
        )
        loss = PolicyDiffusionLoss(policy)
        opt = torch.optim.AdamW(policy.parameters(), 1e-4)

        def train_round(loss=loss, opt=opt):
            for _ in range(args.steps_per_round):
                value = loss(td)["loss_diffusion"]
                opt.zero_grad()
                value.backward()
                opt.step()

        train_s = [args.batch * args.steps_per_round / s for s in _time(train_round, args.repeats)]
        policy.eval()
        act_ms = [
            1000 * s
            for s in _time(lambda policy=policy: policy.sample(td[:1], steps=args.ddim), args.repeats)
        ]
        med_train, med_act = statistics.median(train_s), statistics.median(act_ms)
        base = base or (med_train, med_act)
        n = sum(q.numel() for q in policy.parameters())
        print(
            f"{name:32s} {med_train:7.0f} ({min(train_s):.0f}-{max(train_s):.0f}) ×{med_train / base[0]:.2f}"
            f" {med_act:7.1f} ({min(act_ms):.1f}-{max(act_ms):.1f}) ×{med_act / base[1]:.2f} {n / 1e6:6.2f}M"
        )
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
