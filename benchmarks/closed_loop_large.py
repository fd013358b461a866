"""The closed-loop table at the ``cpu_hour`` preset: data, world model, policies and evaluation in parallel lanes.

    flip-rl collect --suite libero_10 --task 0 1 --episodes 16 --image-size 64 --workers 2 --out DEMOS
    python benchmarks/closed_loop_large.py --root ROOT --demos DEMOS --store STORE --ae-store STORE \\
        --lanes 2 --deadline-min 60
    python benchmarks/closed_loop_large.py --root ROOT --demos DEMOS --store STORE --ae-store STORE --dry-run

ROOT is a new output folder, DEMOS the collected LIBERO HDF5 demos, STORE the clip store the demos are
annotated into (made if missing); ``--ae-store`` may name STORE itself or another, finished store (e.g. a
recipe run's ``RUN/store``) so the autoencoder trains during annotation.

Every step is a ``flip-rl`` command of the ``cpu_hour`` preset (``flip_rl/config.py``). The commands form a
small dependency graph and run ``--lanes`` at a time, one torch thread each, earliest listed first:
annotate the demos into ``--store`` (it resumes, so a copy of a smaller store only gains the new episodes);
train the autoencoder on ``--ae-store`` meanwhile (a store that is complete already, so one lane is not idle
during annotation); then the action, dynamics and value modules, one policy per variant, and closed-loop
evaluations of one init state (both tasks) each, interleaved across variants so that every variant gets the
same number of episodes up to the deadline. No job starts after ``--deadline-min`` minutes; the ones running
finish. A rerun skips finished jobs (``jobs.json``). Prints each job's wall time and writes the pooled
success table to ``<root>/closed_loop.md`` (``benchmarks/closed_loop_table.py``).

Collect the demos first (the first command above; it tops up a folder that already holds some demos,
skipping their init states).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from itertools import zip_longest
from pathlib import Path

HERE = Path(__file__).resolve().parent


@dataclass
class Job:
    """One command: ``name`` (unique), ``argv``, the names of the jobs it waits for."""

    name: str
    argv: list[str]
    deps: list[str] = field(default_factory=list)
    is_eval: bool = False


def build_jobs(args: argparse.Namespace) -> list[Job]:
    """The dependency graph, in launch priority order."""
    root = Path(args.root)
    wm = root / "wm"
    common = ["--preset", "cpu_hour", *args.overrides]
    tasks = [str(t) for t in args.tasks]
    jobs = [
        Job(
            "annotate",
            [
                "flip-rl",
                "annotate",
                "--hdf5",
                args.demos,
                "--tracker",
                "sim",
                "--grid",
                str(args.grid),
                "--horizon",
                str(args.horizon),
                "--out",
                args.store,
            ],
        ),
        Job(
            "autoencoder",
            [
                "flip-rl",
                "train",
                "autoencoder",
                "--store",
                args.ae_store,
                "--run-dir",
                str(wm / "autoencoder"),
                *common,
            ],
        ),
    ]
    train = {
        "action": ["annotate"],
        "dynamics": ["annotate", "autoencoder"],
        "value": ["annotate"],
    }
    # interleaved so that the two lanes train a world-model module and a policy side by side; the policies
    # slowest first (measured at cpu_hour: fv 4.8, v 6.3, f 8.4, dp 12.8 steps/s), so no lane idles at the end
    policies = [f"policy_{v}" for v in sorted(args.variants, key=["fv", "v", "f", "dp"].index)]
    order = [n for pair in zip_longest(["action", "dynamics", "value"], policies) for n in pair if n]
    for name in order:
        if name.startswith("policy_"):
            v = name.split("_", 1)[1]
            jobs.append(
                Job(
                    name,
                    [
                        "flip-rl",
                        "train",
                        "policy",
                        "--store",
                        args.store,
                        "--run-dir",
                        str(root / v / "policy"),
                        *common,
                        f"policy.variant={v}",
                        "policy.acting_threads=1",
                    ],
                    ["annotate"],
                )
            )
        else:
            jobs.append(
                Job(
                    name,
                    ["flip-rl", "train", name, "--store", args.store, "--run-dir", str(wm / name), *common],
                    train[name],
                )
            )
    for off in range(args.first_init_state, args.first_init_state + args.max_init_states):
        for v in args.variants:
            deps = [f"policy_{v}"] + ([] if v == "dp" else ["action", "dynamics", "value"])
            jobs.append(
                Job(
                    f"eval_{v}_{off}",
                    [
                        "flip-rl",
                        "eval",
                        "policy",
                        "--ckpt",
                        str(root / v / "policy" / "ckpt"),
                        "--suite",
                        args.suite,
                        "--tasks",
                        *tasks,
                        "--episodes",
                        "1",
                        "--run-dir",
                        str(root / v / f"eval_off{off}"),
                        *common,
                        f"eval.init_state_offset={off}",
                        "policy.acting_threads=1",
                    ],
                    deps,
                    is_eval=True,
                )
            )
    return jobs


def link_world_model(root: Path, variants: list[str]) -> None:
    """``<root>/<variant>/{action,dynamics,value}`` → ``<root>/wm/...``: the eval looks beside the policy."""
    for v in variants:
        (root / v).mkdir(parents=True, exist_ok=True)
        for m in ("action", "dynamics", "value"):
            link = root / v / m
            if not link.exists() and not link.is_symlink():
                link.symlink_to(root / "wm" / m, target_is_directory=True)


def run(jobs: list[Job], root: Path, lanes: int, deadline_s: float) -> dict[str, dict]:
    """Run ``jobs`` ``lanes`` at a time in priority order; returns (and keeps in ``jobs.json``) their records."""
    state_path = root / "jobs.json"
    done: dict[str, dict] = json.loads(state_path.read_text()) if state_path.exists() else {}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    running: dict[str, tuple[subprocess.Popen, float, object]] = {}
    t0 = time.monotonic()
    failed: dict[
        str, dict
    ] = {}  # of this run (kept in jobs.json too): a rerun retries failed and interrupted jobs
    done = {n: r for n, r in done.items() if r["rc"] == 0}

    def save() -> None:
        tmp = state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(done | failed | {n: {"rc": None} for n in running}, indent=1))
        tmp.replace(state_path)

    while True:
        for name, (proc, start, log) in list(running.items()):
            if proc.poll() is not None:
                log.close()
                rec = {
                    "rc": proc.returncode,
                    "seconds": round(time.monotonic() - start, 1),
                    "started_min": round((start - t0) / 60, 1),
                    "cmd": " ".join(proc.args),
                }
                print(
                    f"[{(time.monotonic() - t0) / 60:5.1f} min] {name}: rc {proc.returncode}, "
                    f"{rec['seconds']:.0f} s",
                    flush=True,
                )
                del running[name]
                (done if proc.returncode == 0 else failed)[name] = rec
                save()
        blocked = set(failed) | {j.name for j in jobs if any(d in failed for d in j.deps)}
        pending = [j for j in jobs if j.name not in done and j.name not in running and j.name not in blocked]
        late = time.monotonic() - t0 > deadline_s
        if late:
            pending = [j for j in pending if not j.is_eval]
        ready = [j for j in pending if all(d in done for d in j.deps)]
        while ready and len(running) < lanes:
            j = ready.pop(0)
            log = (root / "logs" / f"{j.name}.log").open("a")
            print(f"[{(time.monotonic() - t0) / 60:5.1f} min] start {j.name}", flush=True)
            running[j.name] = (
                subprocess.Popen(j.argv, stdout=log, stderr=subprocess.STDOUT, env=env),
                time.monotonic(),
                log,
            )
            save()
        if not running:
            if failed:
                print(f"failed: {sorted(failed)} (logs in {root / 'logs'})", file=sys.stderr)
            return done
        time.sleep(2)


def make_parser() -> argparse.ArgumentParser:
    """The command line (also used by the tests)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", required=True, help="output folder: wm/, <variant>/policy, <variant>/eval_off*")
    p.add_argument("--demos", required=True, help="LIBERO HDF5 folder to annotate")
    p.add_argument("--store", required=True, help="clip store to annotate into and train from")
    p.add_argument("--ae-store", required=True, help="clip store the autoencoder trains on (may be --store)")
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--tasks", type=int, nargs="+", default=[0, 1])
    p.add_argument("--variants", nargs="+", default=["dp", "f", "fv"], choices=["dp", "f", "v", "fv"])
    p.add_argument("--grid", type=int, default=8)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--first-init-state", type=int, default=40)
    p.add_argument("--max-init-states", type=int, default=10, help="init states per variant at most")
    p.add_argument("--lanes", type=int, default=2)
    p.add_argument("--deadline-min", type=float, default=60.0, help="no evaluation starts after this")
    p.add_argument(
        "--dry-run", action="store_true", help="print the jobs and their dependencies, run nothing"
    )
    p.add_argument("overrides", nargs="*", help="config overrides for every flip-rl command")
    return p


def main(argv: list[str] | None = None) -> int:
    p = make_parser()
    args = p.parse_args(argv)
    root = Path(args.root)
    (root / "logs").mkdir(parents=True, exist_ok=True)
    if not args.dry_run and not any(Path(args.demos).glob("*.hdf5")):
        p.error(
            f"--demos {args.demos}: no .hdf5 demos there; collect them first: flip-rl collect --suite "
            f"{args.suite} --task {' '.join(map(str, args.tasks))} --episodes 16 --image-size 64 --out DEMOS"
        )
    if args.ae_store != args.store and not (Path(args.ae_store) / "store.json").exists():
        p.error(f"--ae-store {args.ae_store}: no store.json (expected a finished clip store)")
    jobs = build_jobs(args)
    if args.dry_run:
        for j in jobs:
            print(f"{j.name:16s} after {','.join(j.deps) or '-':32s} {' '.join(j.argv)}")
        return 0
    link_world_model(root, args.variants)
    t0 = time.monotonic()
    done = run(jobs, root, args.lanes, args.deadline_min * 60)
    print(f"total {(time.monotonic() - t0) / 60:.1f} min; finished jobs:")
    for name, rec in done.items():
        print(f"  {name:16s} {rec['seconds']:7.0f} s  (started at {rec['started_min']} min)")
    runs = [["--run", v, *sorted(str(d) for d in (root / v).glob("eval_off*"))] for v in args.variants]
    subprocess.run(
        [
            sys.executable,
            str(HERE / "closed_loop_table.py"),
            *sum(runs, []),
            "--out",
            str(root / "closed_loop.md"),
        ],
        check=False,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
