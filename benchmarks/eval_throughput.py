"""Closed-loop evaluation throughput: episodes per hour and env steps per second for each ``eval.render`` and
``eval.workers``.

    OMP_NUM_THREADS=1 python benchmarks/eval_throughput.py                          # 1 vs 2 workers, 4 × 100 steps
    OMP_NUM_THREADS=1 python benchmarks/eval_throughput.py --episodes 2 --max-steps 20   # a smoke run
    OMP_NUM_THREADS=1 python benchmarks/eval_throughput.py --policy RUN/policy           # a trained policy
    OMP_NUM_THREADS=1 python benchmarks/eval_throughput.py --renders every_step,agent --variants dp,fv

RUN is a recipe run directory with a trained policy (``python recipes/flip_libero.py run_dir=RUN``, at least
up to its ``train_policy`` stage; a policy that plans also needs RUN's action, dynamics and value modules).

Runs :func:`~flip_rl.evaluation.closed_loop.evaluate_closed_loop` (no out_dir, no videos) on the same
episodes (task, init states ``--init-state-offset`` on, step limit ``--max-steps``) once per render setting
(``--renders``) and worker count, with the same agent: by default the acting agent of each ``--variants``
entry at the preset's policy settings with random weights (its output layer starts at zero, so it holds the
arm still and every episode runs to the step limit; its time per chunk is what a trained agent of that size
costs; ``fv`` plans with the preset's beam search over a random world model), or the policy checkpoint
``--policy``. Wall-clock time covers everything an evaluation does per task (worker start-up, env builds,
resets, steps); "w/o env builds" counts the episodes' own seconds only (their steps and the resets between
them, per worker): the rate of a long evaluation, where one env build per task and worker is negligible.
Printed per setting with the load average before and after, the speed-up over the agent's first setting,
and whether the per-episode outcomes agree across settings (they should: each episode has its own seed,
and the agent reads the same frames whatever is rendered).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import torch


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--tasks", default="5", help="comma-separated task ids")
    p.add_argument("--episodes", type=int, default=4, help="episodes per task")
    p.add_argument("--max-steps", type=int, default=100, help="step limit of an episode")
    p.add_argument("--init-state-offset", type=int, default=40)
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts, run in this order")
    p.add_argument("--renders", default="every_step,agent", help="comma-separated eval.render settings")
    p.add_argument("--variants", default="dp", help="random-weight agents, comma-separated (dp, f, v, fv)")
    p.add_argument("--policy", default=None, help="a policy run / checkpoint (default: random-weight agents)")
    p.add_argument("--out", default=None, help="also append the table here (markdown)")
    command = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(command)
    if args.policy is not None and not os.path.exists(args.policy):
        p.error(f"--policy {args.policy}: no such policy run or checkpoint (e.g. RUN/policy of a recipe run)")
    torch.set_num_threads(1)
    from flip_rl.config import load_config
    from flip_rl.evaluation.closed_loop import evaluate_closed_loop, make_agent
    from flip_rl.evaluation.dispatch import world_model_dir_of
    from flip_rl.testing.agents import random_agent

    cfg = load_config(args.preset)
    cfg.eval.video = False
    cfg.eval.max_episode_steps = args.max_steps
    cfg.eval.init_state_offset = args.init_state_offset
    tasks = [int(t) for t in args.tasks.split(",")]
    if args.policy is None:
        agents = [
            (random_agent(cfg, v), f"random-{v}", f"{v} (random weights, preset {args.preset})")
            for v in args.variants.split(",")
        ]
    else:
        from flip_rl.trainers.policy import checkpoint_path

        ckpt = checkpoint_path(args.policy)
        agents = [
            (make_agent(cfg, ckpt, world_model_dir_of(ckpt), device=cfg.device), ckpt, str(args.policy))
        ]
    rows, outcomes = [], {}
    for agent, ckpt, name in agents:
        for render in args.renders.split(","):
            for workers in [int(w) for w in args.workers.split(",")]:
                cfg.eval.render, cfg.eval.workers = render, workers
                load0 = os.getloadavg()
                t0 = time.perf_counter()
                result = evaluate_closed_loop(
                    cfg, ckpt, suite=args.suite, tasks=tasks, episodes=args.episodes, agent=agent
                )
                wall = time.perf_counter() - t0
                load1 = os.getloadavg()
                episodes = [r for rs in result["per_episode"].values() for r in rs]
                steps = sum(r["length"] for r in episodes)
                outcomes[name, render, workers] = [
                    (r["task"], r["init_state"], r["success"], r["length"]) for r in episodes
                ]
                # the episodes' own seconds (reset to end; no env build), per worker: a long evaluation's rate
                busy = sum(r["seconds"] for r in episodes) / min(workers, len(episodes))
                row = (name, render, workers, len(episodes), steps, wall, busy, load0[0], load1[0])
                rows.append((*row, result["success_rate"]))
    lines = [
        f"{args.suite} task(s) {args.tasks}, {args.episodes} episode(s) per task from init state "
        f"{args.init_state_offset}, <= {args.max_steps} steps, {cfg.env.image_size} px, views "
        f"{', '.join(cfg.env.views)}, n_action_steps {cfg.policy.n_action_steps}, history {cfg.data.history}",
        f"machine: {platform.machine()} {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}",
        "",
        "| policy | eval.render | workers | episodes | env steps | wall s | episodes/hour | env steps/s | "
        "speed-up | episodes/hour w/o env builds | speed-up w/o builds | success | load avg before → after |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    base: dict[str, tuple[float, float]] = {}
    for name, render, workers, n, steps, wall, busy, l0, l1, success in rows:
        b_wall, b_busy = base.setdefault(name, (n / wall, n / busy))
        lines.append(
            f"| {name} | {render} | {workers} | {n} | {steps} | {wall:.1f} | {3600 * n / wall:.1f} | "
            f"{steps / wall:.2f} | {n / wall / b_wall:.2f}× | {3600 * n / busy:.1f} | {n / busy / b_busy:.2f}× | "
            f"{success:.2f} | {l0:.2f} → {l1:.2f} |"
        )
    first: dict[str, list] = {}
    for key, o in outcomes.items():
        first.setdefault(key[0], o)
    same = all(o == first[key[0]] for key, o in outcomes.items())
    lines.append("")
    lines.append(
        f"per-episode outcomes (success, length) equal across render settings and worker counts: {same}"
    )
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        with open(args.out, "a") as f:
            f.write(
                f"`{' '.join(['OMP_NUM_THREADS=1 python benchmarks/eval_throughput.py', *command])}`\n\n{text}\n"
            )
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
