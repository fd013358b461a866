"""Does a trained policy reproduce its demos? Open-loop chunk errors on training and held-out demos, and
optionally closed loop from training demos' init states against their recorded end-effector paths.

    python benchmarks/policy_diagnostics.py --policy RUN/policy --store RUN/store
    python benchmarks/policy_diagnostics.py --policy RUN/policy --store RUN/store --follow 3   # + LIBERO
    python benchmarks/policy_diagnostics.py --policy RUN/policy --store RUN/store --heldout RUN2/store

``--heldout STORE2`` scores every episode of a second store (demos of the same task the policy never saw,
e.g. ``python recipes/flip_libero.py run_dir=RUN2 stages=[collect,annotate] collect.placements=random
collect.init_state_offset=100``) as the split ``heldout``. ``--policy`` may name one ``step_*`` checkpoint.

Prints one line per split (normalised MSE of the executed part of each chunk, per action dimension, and
gripper-command agreement), per split and ``--frames`` index the between-demo agreement (correlation /
RMSE / spread across demos of the mean executed action, per dimension) and, with ``--follow N``, one line per followed demo (the step where the end
effector first left the demo's path by more than ``--tolerance`` m, the largest distance, success).
See :mod:`flip_rl.evaluation.policy_diagnostics`.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from flip_rl.config import load_config
from flip_rl.data.store import ClipStore
from flip_rl.evaluation.policy_diagnostics import between_demo_agreement, follow_demo, open_loop_errors
from flip_rl.trainers.policy import load_policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="a policy run dir or its ckpt/")
    p.add_argument("--store", required=True)
    p.add_argument("--train-episodes", type=int, default=5, help="training demos scored open loop")
    p.add_argument("--follow", type=int, default=0, help="training demos followed in closed loop (LIBERO)")
    p.add_argument("--tolerance", type=float, default=0.02, help="departure distance of the end effector (m)")
    p.add_argument(
        "--frames", type=int, nargs="+", default=[0, 20, 40], help="frame indices compared across demos"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--heldout", default=None, help="a second store whose episodes are all held out")
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config("tiny", [])
    policy = load_policy(args.policy, cfg=cfg.policy)
    store = ClipStore.open(
        args.store,
        history=policy.dims.history,
        future=policy.dims.plan_horizon,
        action_horizon=policy.dims.action_horizon,
    )
    names = ["x", "y", "z", "roll", "pitch", "yaw", "grip"]
    out: dict = {"policy": args.policy}
    stores = {"train": store, "val": store}
    splits = [("train", store.episode_ids("train")[: args.train_episodes]), ("val", store.episode_ids("val"))]
    if args.heldout:
        stores["heldout"] = ClipStore.open(
            args.heldout,
            history=policy.dims.history,
            future=policy.dims.plan_horizon,
            action_horizon=policy.dims.action_horizon,
        )
        splits.append(("heldout", stores["heldout"].episode_ids()))
    for split, ids in splits:
        if not ids:
            continue
        r = open_loop_errors(policy, stores[split], ids)
        out[split] = {k: v for k, v in r.items() if k != "per_episode"}
        dims = " ".join(f"{n} {v:.3f}" for n, v in zip(names, r["mse_per_dim"], strict=True))
        print(
            f"open loop {split:5s} ({len(ids)} demos, {r['frames']} frames): mse {r['mse']:.4f} | {dims} | "
            f"gripper agreement {r['gripper_agreement']:.3f}"
        )
    everything = [("train", store.episode_ids("train")), ("val", store.episode_ids("val"))]
    if args.heldout:
        everything.append(("heldout", stores["heldout"].episode_ids()))
    for split, ids in everything:
        if len(ids) < 3:
            continue
        r = between_demo_agreement(policy, stores[split], ids, frames=args.frames)
        out.setdefault("between_demos", {})[split] = r
        for f, row in r["frames"].items():
            cells = " ".join(
                f"{n} {c:+.2f}/{e:.3f}/{s:.3f}"
                for n, c, e, s in zip(names[:6], row["correlation"], row["rmse"], row["spread"], strict=False)
            )
            print(f"between demos {split:5s} frame {f:3d} ({row['demos']} demos): corr/rmse/spread {cells}")
    if args.follow:
        from flip_rl.evaluation.closed_loop import make_agent_env

        info = store.episodes[store.episode_ids("train")[0]]
        env = make_agent_env(cfg, info["suite"], int(info["task_id"]), policy.dims.image_size, 0)
        out["follow"] = []
        try:
            for eid in store.episode_ids("train")[: args.follow]:
                r = follow_demo(policy, store, eid, env, tolerance=args.tolerance)
                out["follow"].append({k: v for k, v in r.items() if k != "ee_distance"})
                print(
                    f"follow demo {eid}: left the demo's path (> {args.tolerance} m) at step {r['departure_step']} of "
                    f"{r['demo_length']}, max distance {r['max_distance']:.3f} m, success {r['success']} "
                    f"after {r['length']} steps"
                )
        finally:
            env.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
