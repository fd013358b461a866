"""One closed-loop episode of a policy, step by step: where the hand is against an object, and what it commands.

    python benchmarks/policy_trace.py --policy RUN/dp/policy --task 5 --init-state 5 --every 6

Prints, every ``--every`` steps: the hand's position minus the object's origin (m, world frame), the object's
height (m), the finger opening (m) and the executed action's x / y / z / gripper commands. The object is
``--object`` (default: the first object of LIBERO's object-state observation). Read it beside the same
columns of a demo (``--demo-store STORE --demo-episode E``, a store collected with ``env.object_state=true``,
whose proprio carries the object's pose) to see where the policy leaves the demos.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from flip_rl.config import load_config
from flip_rl.data.schema import ACTION, EPISODE, PROPRIO
from flip_rl.data.store import open_store
from flip_rl.evaluation.closed_loop import make_agent, make_agent_env

COLUMNS = "step, hand - object x / y / z (m), object z (m), finger (m), action x / y / z / gripper"


def trace_episode(
    policy: str, task: int, init_state: int, steps: int, obj: str | None
) -> tuple[np.ndarray, bool]:
    """Rows of :data:`COLUMNS` for every step of one episode, and whether it succeeded."""
    cfg = load_config("tiny", [f"env.tasks=[{task}]", f"eval.max_episode_steps={steps}"])
    agent = make_agent(cfg, policy)
    env = make_agent_env(cfg, cfg.env.suite, task, agent.policy.dims.image_size, 0, [init_state])
    torch.manual_seed(cfg.seed + 1000 * task + init_state)  # the evaluation's seed of this episode
    base = env.base_env
    td = env.reset()
    name = obj or next(
        k[: -len("_pos")] for k in base.last_raw_obs if k.endswith("_pos") and "robot0" not in k
    )
    rows, success = [], False
    try:
        for t in range(steps):
            td = agent(td)
            raw = base.last_raw_obs
            a = td.get(ACTION).numpy()
            offset = raw["robot0_eef_pos"] - raw[f"{name}_pos"]
            rows.append((t, *offset, raw[f"{name}_pos"][2], raw["robot0_gripper_qpos"][0], *a[[0, 1, 2, 6]]))
            td = env.step(td)
            success = bool(td.get(("next", "success")).any())
            if bool(td.get(("next", "done")).any()):
                break
            td = td.get("next")
    finally:
        env.close()
    return np.asarray(rows), success


def demo_rows(store_path: str, episode: int) -> np.ndarray:
    """The same columns for a stored demo whose proprio carries the object-state (book first: values 15-17)."""
    td = open_store(store_path).storage[:]
    m = td.get(EPISODE) == episode
    p, a = td.get(PROPRIO)[m].numpy(), td.get(ACTION)[m].numpy()
    if p.shape[1] < 18:
        raise SystemExit(f"{store_path}: proprio has {p.shape[1]} values; collect with env.object_state=true")
    t = np.arange(len(p))[:, None]
    return np.concatenate([t, p[:, 9:12] - p[:, 15:18], p[:, 17:18], p[:, 7:8], a[:, [0, 1, 2, 6]]], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--task", type=int, default=5)
    ap.add_argument("--init-state", type=int, default=0)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--every", type=int, default=6)
    ap.add_argument("--object", default=None)
    ap.add_argument("--demo-store", default=None)
    ap.add_argument("--demo-episode", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    np.set_printoptions(precision=3, suppress=True, linewidth=160)
    rows, success = trace_episode(args.policy, args.task, args.init_state, args.steps, args.object)
    print(
        f"policy {args.policy}, task {args.task}, init state {args.init_state}: success={success}, {len(rows)} steps"
    )
    print(COLUMNS)
    for row in rows[:: args.every]:
        print(row)
    if args.demo_store:
        print(f"demo {args.demo_episode} of {args.demo_store}")
        for row in demo_rows(args.demo_store, args.demo_episode)[:: max(1, args.every // 2)]:
            print(row)


if __name__ == "__main__":
    main()
