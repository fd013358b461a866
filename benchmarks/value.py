"""Frame-level (clip_length 1, original LIV) vs clip-level LIV values, trained the same way on one store.

Prints, for each, the value-curve metrics on the store's held-out successful demos (Spearman with time,
fraction of steps where the value drops, total variation over range), the success AUC where failed episodes
exist, the goal-state margin over another task's instruction, and training time; writes them with the
command to ``benchmarks/results/value.md`` and the curves to ``benchmarks/results/value_curves.png``.

    python recipes/flip_libero.py run_dir=RUN stages=[collect,annotate]   # once: LIBERO demos -> RUN/store
    nice python benchmarks/value.py --store RUN --failures RUN/demos/failures
    nice python benchmarks/value.py --synthetic value.train.steps=5 --results OUT   # no LIBERO: write_synthetic_store

``--store`` is a clip store or a recipe run directory (its ``store/``); ``--failures`` a folder of LIBERO HDF5
files holding failed episodes (collection keeps the expert's failed attempts in ``DEMOS/failures``, so a
recipe run has ``RUN/demos/failures`` when an attempt failed). The two values train into ``--run-dir``
(default ``runs/bench_value``, made if missing); ``--results`` (default ``benchmarks/results``) receives
value.md, value.json and value_curves.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import torch

from flip_rl.config import load_config
from flip_rl.data.value_samples import view_pixels
from flip_rl.testing.benchmark_args import check_work_dir, resolve_store
from flip_rl.trainers.value import curve_episodes, load_value_module, open_store, train, value_metrics
from flip_rl.viz.values import plot_value_curves

RESULTS = Path(__file__).resolve().parent / "results"


class WithFailures:
    """A store plus failed episodes read from LIBERO HDF5 files (the expert's discarded attempts), as held-out
    "val" episodes with ``success=False`` — for the success AUC only (the value never trains on them).

    Frames are ``obs/<view>_rgb`` rows flipped upright, as the store's import does.
    """

    def __init__(self, store, paths: list[Path], view: str = "agentview"):
        import h5py
        from tensordict import TensorDict

        from flip_rl.data.schema import PIXELS, SUCCESS, TASK_INDEX

        self.store = store
        self.extra: list[TensorDict] = []
        index = {t["language_instruction"]: t["task_index"] for t in store.tasks}
        for path in paths:
            with h5py.File(path, "r") as f:
                language = json.loads(f["data"].attrs["problem_info"])["language_instruction"]
                if language not in index:
                    continue
                for key in sorted(f["data"].keys()):
                    demo = f["data"][key]
                    if bool(demo.attrs.get("success", False)):
                        continue
                    pix = torch.from_numpy(demo["obs"][f"{view}_rgb"][()]).permute(0, 3, 1, 2).flip(-2)
                    n = pix.shape[0]
                    self.extra.append(
                        TensorDict(
                            {
                                PIXELS: pix[:, None],
                                TASK_INDEX: torch.full((n,), index[language]),
                                SUCCESS: torch.zeros(n, dtype=torch.bool),
                            },
                            [n],
                        )
                    )
        self.base = max(store.episode_ids(None)) + 1
        self.tasks, self.language_table, self.meta = store.tasks, store.language_table, store.meta

    def episode_ids(self, split):
        ids = self.store.episode_ids(split)
        return ids + [self.base + i for i in range(len(self.extra))] if split in ("val", None) else ids

    def episode(self, eid):
        return self.extra[eid - self.base] if eid >= self.base else self.store.episode(eid)


METRICS = [
    ("spearman", "Spearman(value, time) ↑"),
    ("drop_fraction", "steps where value drops ↓"),
    ("tv_over_range", "total variation / range ↓ (1 = monotone)"),
    ("success_auc", "success AUC (final state) ↑"),
    ("goal_margin_vs_other_language", "goal value: own − other instruction ↑"),
    ("value_first", "mean value at step 0"),
    ("value_last", "mean value at the last step"),
    ("seconds", "training time (s)"),
]


def _fmt(v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--store", help="a clip store, or a recipe run directory RUN (uses RUN/store)")
    src.add_argument("--synthetic", action="store_true", help="use write_synthetic_store instead of --store")
    p.add_argument("--failures", default=None, help="folder of LIBERO HDF5 files with failed episodes (AUC)")
    p.add_argument("--run-dir", default="runs/bench_value", help="where the values train (made if missing)")
    p.add_argument("--clip-lengths", type=int, nargs="+", default=[1, 4])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--results", default=str(RESULTS))
    p.add_argument("overrides", nargs="*", default=[], help="config overrides, e.g. value.train.steps=300")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]
    run_dir = check_work_dir(p, args.run_dir)
    if args.failures and not sorted(Path(args.failures).glob("*.hdf5")):
        p.error(f"--failures {args.failures}: no .hdf5 files there")

    if args.synthetic:
        from flip_rl.testing.stores import write_synthetic_store

        store_path = run_dir / "synthetic_store"
        if not store_path.exists():
            write_synthetic_store(store_path, tasks=2, episodes_per_task=5, length=40, image_size=64, views=2)
        source = f"write_synthetic_store({store_path}) — NOT LIBERO data"
    else:
        store_path = resolve_store(p, args.store)
        source = f"{store_path}"
    store = open_store(store_path)
    n_train, n_val = len(store.episode_ids("train")), len(store.episode_ids("val"))
    if args.failures:
        store = WithFailures(store, sorted(Path(args.failures).glob("*.hdf5")))
        source += f" + {len(store.extra)} failed episode(s) from {args.failures} (AUC only)"
    print(
        f"store {source}: {n_train} train / {n_val} val episodes, tasks {[t['language_instruction'] for t in store.tasks]}"
    )

    results, modules = {}, {}
    for c in args.clip_lengths:
        cfg = load_config("tiny", [f"value.clip_length={c}", "value.train.logger=''"] + list(args.overrides))
        t0 = time.perf_counter()
        summary = train(cfg, store, run_dir / f"clip{c}")
        seconds = time.perf_counter() - t0
        module = load_value_module(run_dir / f"clip{c}")
        metrics = value_metrics(module, store)
        metrics["seconds"] = seconds if summary["steps_this_run"] else float("nan")
        metrics["steps"] = summary["steps"]
        metrics["first_loss"], metrics["last_loss"] = summary["first_loss"], summary["last_loss"]
        results[c], modules[c] = metrics, module
        print(json.dumps({k: v for k, v in metrics.items() if k != "episodes"}, default=str))

    labels = {
        c: ("frame-level (clip_length 1)" if c == 1 else f"clip-level (clip_length {c})") for c in results
    }
    header = "| metric | " + " | ".join(labels[c] for c in results) + " |"
    lines = [header, "|" + "---|" * (len(results) + 1)]
    for key, name in METRICS:
        lines.append(
            f"| {name} | " + " | ".join(_fmt(float(results[c].get(key, math.nan))) for c in results) + " |"
        )
    table = "\n".join(lines)
    print(table)

    first = next(iter(modules.values()))
    episodes = curve_episodes(store, first.network.cfg.max_plot_episodes)
    language = torch.as_tensor(store.language_table, dtype=torch.float32)
    curves = {labels[c]: [] for c in modules}
    titles = []
    for eid, task in episodes:
        rows = store.episode(eid)
        titles.append(f"ep {eid}: {store.tasks[task]['language_instruction']}")
        for c, module in modules.items():
            curves[labels[c]].append(
                module.value_curve(view_pixels(rows, module.network.view, eid), language[task])
            )
    out_dir = Path(args.results)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = plot_value_curves(curves, out_dir / "value_curves.png", titles, first.value_scale)

    any_res = next(iter(results.values()))
    command = "nice python benchmarks/value.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    md = [
        "# Value module: frame-level vs clip-level LIV",
        "",
        f"Command: `{command}`",
        "",
        f"Store: {source} — {n_train} train / {n_val} val episodes, metrics on the {any_res['split']} split's "
        f"successful episodes {any_res['episodes']}; {any_res['n_failures']} failed episodes for the AUC.",
        f"Training: tiny preset, {any_res['steps']} steps each, same seed; {torch.get_num_threads()} CPU thread(s).",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, no GPU used; load average {load0:.1f} at the "
        f"start, {os.getloadavg()[0]:.1f} at the end.",
        "",
        table,
        "",
        f"![value curves]({png.name})",
        "",
    ]
    (out_dir / "value.md").write_text("\n".join(md))
    (out_dir / "value.json").write_text(
        json.dumps({str(c): r for c, r in results.items()}, indent=2, default=str)
    )
    print(f"wrote {out_dir / 'value.md'} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
