"""LIBERO env speed: step time without cameras and with two views (64/128 px, anti-aliasing off/on),
and the time to re-render a 300-step episode from its saved states.

    python benchmarks/env_speed.py [--steps 60] [--task 0]

Prints wall-clock and process-CPU milliseconds (CPU time is less sensitive to other load on the machine).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def _time(fn, n):
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return (time.perf_counter() - w0) / n * 1e3, (time.process_time() - c0) / n * 1e3


def _step_time(env, steps: int):
    """Mean wall/CPU ms of ``env.step`` with small random actions; also returns the visited states."""
    from tensordict import TensorDict

    env.reset()
    rng = np.random.default_rng(0)
    collected = []

    def step():
        a = torch.as_tensor(rng.uniform(-0.3, 0.3, 7), dtype=torch.float32)
        td = env.step(TensorDict({"action": a}, batch_size=[]))["next"]
        collected.append(td["obs", "sim_state"].numpy().copy())

    step()  # warm-up
    wall, cpu = _time(step, steps)
    return wall, cpu, np.stack(collected)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--replay-steps", type=int, default=300)
    args = p.parse_args()
    torch.set_num_threads(1)
    from flip_rl.envs.libero import make_libero_env
    from flip_rl.envs.replay import StateRenderer

    views2 = ("agentview", "robot0_eye_in_hand")
    states = None
    for views, size, aa in [
        ((), 64, False),
        (views2, 64, False),
        (views2, 64, True),
        (views2, 128, False),
        (views2, 128, True),
    ]:
        env = make_libero_env(
            "libero_10", args.task, image_size=size, views=views, antialias=aa, init_state_id=0
        )
        wall, cpu, collected = _step_time(env, args.steps)
        label = "no cameras" if not views else f"{len(views)} views {size} px AA {'on' if aa else 'off'}"
        print(f"step  {label:26s}: {wall:7.1f} ms wall  {cpu:7.1f} ms CPU")
        if states is None:
            states = collected
        env.close()
    reps = int(np.ceil(args.replay_steps / len(states)))
    episode = np.concatenate([states] * reps)[: args.replay_steps]
    for size in (64, 128):
        r = StateRenderer("libero_10", args.task, image_size=size, views=views2)
        r.render_rgb(episode[:2])
        w0, c0 = time.perf_counter(), time.process_time()
        r.render_rgb(episode)
        print(
            f"re-render {len(episode)} steps, 2 views {size} px: {time.perf_counter() - w0:6.1f} s wall  "
            f"{time.process_time() - c0:6.1f} s CPU"
        )
        r.close()


if __name__ == "__main__":
    main()
