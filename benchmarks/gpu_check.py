"""GPU check of what the recipe runs, at paper shapes: every module through its trainer, planning, bf16, compile.

    python benchmarks/gpu_check.py                  # CUDA, preset=paper shapes; sized for ~8 min on one H100
    python benchmarks/gpu_check.py --cpu-smoke      # the same checks at tiny sizes on the CPU (~1 min)
    python benchmarks/gpu_check.py --modules action,plan --steps 5 --budget 300 --work WORK   # keep WORK's files

From a small synthetic store of the preset's shapes (paper: 128 px, 2 views, history 16, L 16, 23×23 points,
384-d language), for fp32 and then bf16 autocast, each module (autoencoder, action, dynamics, value, policy)
is trained through ``flip_rl.trainers.<module>.train`` (the recipe's entry point: Trainer, store sampling,
checkpoint, the end-of-training validation) for ``--steps`` steps at the preset's batch size, resumed for
one more step, and (fp32 pass) evaluated with ``evaluate()``; then one planning step at B×A = 4×4 with the
preset's horizon and denoising steps; then the same with ``torch.compile`` (bf16), counting graph breaks
(first step) and recompiles (later steps). One line per check: its figures, ``FAIL <error>`` or ``SKIP``.
Figures: median train-step time after the first step (the step itself, batch transfer included), peak GPU
memory of the check (``torch.cuda.max_memory_allocated``), loss, and the evaluation's headline metric.

``--budget`` (seconds, default 420 on CUDA) skips the checks that would start after it (the one running
then still finishes), so a slow card still reports what it ran within about 8 minutes. ``--cpu-smoke`` uses the tiny preset with small widths and compiles with the
``eager`` backend (graph capture, breaks and recompiles, no code generation); its times are not figures.
Without CUDA and without ``--cpu-smoke`` it prints one SKIP line and exits 0. Exit status 1 on any FAIL.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import inspect
import os
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("TQDM_DISABLE", "1")

import torch  # noqa: E402

from flip_rl.config import FlipConfig, load_config  # noqa: E402
from flip_rl.data.schema import HISTORY_PIXELS, LANGUAGE_EMBEDDING  # noqa: E402
from flip_rl.testing.stores import write_synthetic_store  # noqa: E402
from flip_rl.trainers.trainer import Trainer  # noqa: E402

MODULES = ("autoencoder", "action", "dynamics", "value", "policy")
EMBEDDING_DIM = 384  # all-MiniLM-L6-v2, the packaged sentence encoder
HEADLINE = {  # the metric each module's evaluate() is reported by
    "autoencoder": "psnr",
    "action": "ade_moving",
    "dynamics": "psnr_mean",
    "value": "spearman",
    "policy": "action_mse",
}

# tiny sizes for --cpu-smoke (the tiny preset with narrow modules, as the trainer tests use)
SMOKE = [
    "data.history=2",
    "annotate.grid=4",
    "annotate.horizon=4",
    "env.image_size=32",
    "autoencoder.block_out_channels=[8,8]",
    "autoencoder.norm_num_groups=4",
    "autoencoder.train.batch_size=8",
    "autoencoder.scale_batches=2",
    "action.hidden=32",
    "action.enc_layers=1",
    "action.dec_layers=1",
    "action.heads=2",
    "action.eval_samples=2",
    "action.train.batch_size=4",
    "dynamics.hidden=32",
    "dynamics.depth=2",
    "dynamics.heads=2",
    "dynamics.num_inference_steps=2",
    "dynamics.eval_clips=2",
    "dynamics.eval_batch=2",
    "dynamics.train.batch_size=2",
    "value.conv_channels=[8,16,16]",
    "value.frame_dim=32",
    "value.embed_dim=16",
    "value.language_hidden=32",
    "value.clip_length=2",
    "value.train.batch_size=4",
    "policy.hidden=32",
    "policy.depth=1",
    "policy.heads=2",
    "policy.inference_steps=2",
    "policy.eval_steps_sweep=[2]",
    "policy.train.batch_size=4",
    "planner.num_inference_steps=2",
]
# both modes: one validation / eval batch where the section has a count (the check is the code path)
FEW_BATCHES = [
    "autoencoder.val_batches=1",
    "action.val_batches=1",
    "value.val_batches=1",
    "policy.eval_batches=1",
]


@dataclasses.dataclass
class Check:
    """One line of the report."""

    name: str
    status: str  # ok | FAIL | SKIP
    text: str


class Report:
    """Prints one line per check as it finishes; remembers them for the summary and the exit status."""

    def __init__(self, budget: float | None) -> None:
        self.checks: list[Check] = []
        self.t0 = time.perf_counter()
        self.budget = budget

    def over_budget(self) -> bool:
        return self.budget is not None and time.perf_counter() - self.t0 > self.budget

    def run(self, name: str, fn: Callable[[], str]) -> bool:
        """Run a check; prints ``name: figures`` or ``name: FAIL ...``; returns whether it passed."""
        if self.over_budget():
            self._add(Check(name, "SKIP", f"over the {self.budget:.0f} s budget"))
            return False
        try:
            text = fn()
        except Exception as e:  # every check reports, then the run fails
            where = traceback.extract_tb(e.__traceback__)[-1]
            msg = str(e).strip().splitlines()[0][:240] if str(e).strip() else ""
            self._add(
                Check(name, "FAIL", f"{type(e).__name__}: {msg} ({Path(where.filename).name}:{where.lineno})")
            )
            traceback.print_exc(limit=-4, file=sys.stderr)
            return False
        self._add(Check(name, "ok", text))
        return True

    def _add(self, check: Check) -> None:
        self.checks.append(check)
        prefix = "" if check.status == "ok" else f"{check.status} "
        print(f"  {check.name:<32} {prefix}{check.text}", flush=True)

    def summary(self) -> str:
        n = {s: sum(c.status == s for c in self.checks) for s in ("ok", "FAIL", "SKIP")}
        verdict = "FAIL" if n["FAIL"] else "OK"
        return (
            f"gpu_check: {verdict} - {len(self.checks)} checks, {n['ok']} ok, {n['FAIL']} FAIL, "
            f"{n['SKIP']} skipped, {time.perf_counter() - self.t0:.0f} s"
        )


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak(device: torch.device) -> str:
    if device.type != "cuda":
        return "peak n/a (CPU)"
    return f"peak {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"


def compile_counts() -> tuple[int, int]:
    """(graph breaks, frames compiled) so far, from torch._dynamo's counters."""
    from torch._dynamo.utils import counters

    return sum(counters["graph_break"].values()), int(counters["frames"]["total"])


def reset_compile_counts() -> None:
    import torch._dynamo

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()


@contextlib.contextmanager
def step_timer(device: torch.device) -> Iterator[dict[str, Any]]:
    """Times every ``Trainer.train_step`` (synchronised); records the compile counters after the first."""
    original = Trainer.train_step
    record: dict[str, Any] = {"times": [], "after_first": None}

    def timed(self: Trainer, batch: Any) -> dict[str, float]:
        sync(device)
        t0 = time.perf_counter()
        out = original(self, batch)
        sync(device)
        record["times"].append(time.perf_counter() - t0)
        if record["after_first"] is None:
            record["after_first"] = compile_counts()
        return out

    Trainer.train_step = timed  # type: ignore[method-assign]
    try:
        yield record
    finally:
        Trainer.train_step = original  # type: ignore[method-assign]


def module_overrides(name: str, steps: int, amp: str, compile_on: bool, backend: str) -> list[str]:
    t = f"{name}.train"
    return [
        f"{t}.steps={steps}",
        f"{t}.amp_dtype={amp}",
        f"{t}.compile={str(compile_on).lower()}",
        f"{t}.compile_backend={backend}",
        f"{t}.logger=''",
        f"{t}.val_every=0",
        f"{t}.ckpt_every=1000000",
        f"{t}.log_every=1000000",
    ]


def call_train(trainer: Any, cfg: FlipConfig, store: Any, run: Path) -> dict[str, Any]:
    """``trainer.train(cfg, store, run_dir)`` as the recipe calls it, without progress bars where possible."""
    kwargs = {"progress": False} if "progress" in inspect.signature(trainer.train).parameters else {}
    return trainer.train(cfg, store, str(run), **kwargs)


class GpuCheck:
    def __init__(self, args: argparse.Namespace, device: torch.device, work: Path) -> None:
        self.args, self.device, self.work = args, device, work
        self.smoke = args.cpu_smoke
        self.base = (SMOKE if self.smoke else []) + FEW_BATCHES + [f"device={device.type}", "threads=0"]
        self.preset = "tiny" if self.smoke else "paper"
        self.backend = "eager" if self.smoke else "inductor"
        self.cfg = load_config(self.preset, self.base)
        self.store: Any = None

    def config(self, name: str, steps: int, amp: str, compile_on: bool) -> FlipConfig:
        # dynamics: the autoencoder beside it (run.parent / "autoencoder"), trained there first if missing
        return load_config(
            self.preset, self.base + module_overrides(name, steps, amp, compile_on, self.backend)
        )

    def make_store(self) -> str:
        c = self.cfg
        t0 = time.perf_counter()
        self.store = write_synthetic_store(
            self.work / "store",
            tasks=2,
            episodes_per_task=3,
            length=12 if self.smoke else 24,
            image_size=c.env.image_size,
            views=len(c.env.views),
            grid=c.annotate.grid,
            horizon=c.annotate.horizon,
            history=c.data.history,
            future=c.annotate.horizon,
            action_horizon=c.policy.action_horizon,
            language_encoder="hash:16" if self.smoke else f"hash:{EMBEDDING_DIM}",
        )
        return (
            f"{c.env.image_size} px, {len(c.env.views)} views, history {c.data.history}, L {c.annotate.horizon}, "
            f"{c.annotate.grid}×{c.annotate.grid} points, {self.store.num_frames('train')} train frames "
            f"({time.perf_counter() - t0:.1f} s)"
        )

    def train(self, name: str, amp: str, compile_on: bool, tag: str) -> str:
        """Train ``name`` for ``--steps`` steps through its trainer; figures of the steps after the first."""
        run = self.work / tag / name
        cfg = self.config(name, self.args.steps, amp, compile_on)
        trainer = importlib.import_module(f"flip_rl.trainers.{name}")
        if compile_on:
            reset_compile_counts()
        reset_peak(self.device)
        t0 = time.perf_counter()
        with step_timer(self.device) as rec:
            result = call_train(trainer, cfg, self.store, run)
        wall = time.perf_counter() - t0
        times = rec["times"]
        if result.get("steps") != self.args.steps or len(times) != self.args.steps:
            raise RuntimeError(
                f"trained {result.get('steps')} steps ({len(times)} timed), expected {self.args.steps}"
            )
        later = times[1:] or times
        batch = getattr(cfg, name).train.batch_size
        text = (
            f"batch {batch}: step {statistics.median(later) * 1e3:.1f} ms (first {times[0]:.2f} s), "
            f"{peak(self.device)}, loss {result['first_loss']:.4g} -> {result['last_loss']:.4g}, "
            f"train()+validation {wall:.1f} s"
        )
        if compile_on:
            breaks, frames = compile_counts()
            first = rec["after_first"] or (0, 0)
            text += f", graph breaks {first[0]}, recompiles {frames - first[1]}"
        return text

    def resume(self, name: str, amp: str, tag: str) -> str:
        """One more step from the checkpoint the train check wrote (the recipe's rerun)."""
        run = self.work / tag / name
        cfg = self.config(name, self.args.steps + 1, amp, False)
        trainer = importlib.import_module(f"flip_rl.trainers.{name}")
        result = call_train(trainer, cfg, self.store, run)
        done = result.get("steps_this_run", result.get("steps"))
        if result.get("steps") != self.args.steps + 1 or done not in (1, None):
            raise RuntimeError(
                f"resume ran to step {result.get('steps')} ({done} steps this run), expected 1 more"
            )
        val = result.get("val") or ({"psnr": result["val_psnr"]} if "val_psnr" in result else {})
        return f"resumed at step {self.args.steps}, 1 more step, {len(val)} validation metrics"

    def evaluate(self, name: str, tag: str) -> str:
        run = self.work / tag / name
        cfg = self.config(name, self.args.steps + 1, "none", False)
        trainer = importlib.import_module(f"flip_rl.trainers.{name}")
        reset_peak(self.device)
        t0 = time.perf_counter()
        out = trainer.evaluate(cfg, str(self.work / "store"), str(run / "ckpt"), out_dir=str(run / "eval"))
        key = HEADLINE[name]
        value = out.get(key)
        shown = f"{value:.4g}" if isinstance(value, float | int) else str(value)
        return f"{key} {shown}, {time.perf_counter() - t0:.1f} s, {peak(self.device)}"

    def plan(self, amp: str, compile_on: bool, tag: str) -> str:
        """One planning step of B×A = 4×4 with the trained modules of the fp32 pass."""
        from flip_rl.planners.beam_search import BeamSearchPlanner
        from flip_rl.planners.factory import WorldShapes, load_world_model, make_world_model_env

        c = self.cfg
        planner_amp = "none" if amp in ("fp32", "none") else amp  # the planner spells fp32 "none"
        pc = dataclasses.replace(
            c.planner, beams=4, candidates=4, steps=1, amp_dtype=planner_amp, compile=compile_on
        )
        if compile_on:
            reset_compile_counts()
        reset_peak(self.device)
        wm = load_world_model(self.work / tag, pc, self.device)
        shapes = WorldShapes(
            c.data.history,
            len(c.env.views),
            c.env.image_size,
            c.annotate.horizon,
            c.annotate.grid**2,
            int(torch.as_tensor(self.store.language_table).shape[-1]),
        )
        env = make_world_model_env(wm, shapes, seed=c.seed)
        obs = self.store.sample(1, split="val", generator=torch.Generator().manual_seed(0))
        start = env.reset(obs.select(HISTORY_PIXELS, LANGUAGE_EMBEDDING).to(env.device))
        planner = BeamSearchPlanner(env, pc)
        times = []
        counts_after_first = None
        for _ in range(3):
            sync(self.device)
            t0 = time.perf_counter()
            with torch.no_grad():
                planner(start.clone())
            sync(self.device)
            times.append(time.perf_counter() - t0)
            if counts_after_first is None:
                counts_after_first = compile_counts()
        step = statistics.median(times[1:])
        text = (
            f"L {shapes.horizon}, {pc.num_inference_steps} {pc.sampler} steps: step {step:.2f} s "
            f"(first {times[0]:.1f} s), {peak(self.device)}; × H={c.planner.steps} ≈ {step * c.planner.steps:.1f} s"
        )
        if compile_on:
            breaks, frames = compile_counts()
            text += f", graph breaks {counts_after_first[0]}, recompiles {frames - counts_after_first[1]}"
        return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cpu-smoke", action="store_true", help="the same checks at tiny sizes on the CPU")
    p.add_argument("--steps", type=int, default=None, help="train steps per check (default 3; smoke 2)")
    p.add_argument("--modules", default=",".join((*MODULES, "plan")), help="subset of the checks")
    p.add_argument("--precisions", default="fp32,bf16", help="autocast passes (fp32 first: it evaluates)")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile pass")
    p.add_argument("--budget", type=float, default=None, help="seconds; later checks SKIP (CUDA default 420)")
    p.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    args = p.parse_args(argv)

    if args.cpu_smoke:
        device = torch.device("cpu")
        torch.set_num_threads(1)
    elif torch.cuda.is_available():
        device = torch.device("cuda")
        args.budget = 420.0 if args.budget is None else args.budget
    else:
        print(
            "gpu_check: SKIP - no CUDA device (torch.cuda.is_available() is False); --cpu-smoke runs on CPU"
        )
        return 0
    args.steps = args.steps or (2 if args.cpu_smoke else 3)
    wanted = set(args.modules.split(","))
    precisions = [x for x in args.precisions.split(",") if x]
    card = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else "CPU (smoke: tiny sizes, times are not figures)"
    )
    print(f"gpu_check on {card}; torch {torch.__version__}; {args.steps} steps per train check", flush=True)

    real_compile = torch.compile
    if args.cpu_smoke:  # the planner compiles with torch.compile's default backend: graph capture only here
        torch.compile = functools.partial(real_compile, backend="eager")  # type: ignore[assignment]
    report = Report(args.budget)
    with contextlib.ExitStack() as stack:
        work = Path(args.work) if args.work else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        check = GpuCheck(args, device, work)
        print(f"preset {check.preset}{' (smoke sizes)' if args.cpu_smoke else ''} on {device}", flush=True)
        if not report.run("store", check.make_store):
            print(report.summary())
            return 1
        for i, amp in enumerate(precisions):
            tag = amp
            for name in (m for m in MODULES if m in wanted):
                if report.run(f"train {name} {amp}", functools.partial(check.train, name, amp, False, tag)):
                    report.run(f"resume {name} {amp}", functools.partial(check.resume, name, amp, tag))
                    if i == 0:
                        report.run(f"evaluate {name}", functools.partial(check.evaluate, name, tag))
            if "plan" in wanted:
                report.run(f"plan step 4x4 {amp}", functools.partial(check.plan, amp, False, precisions[0]))
        if not args.no_compile:
            amp = precisions[-1] if precisions else "bf16"
            for name in (m for m in MODULES if m in wanted):
                report.run(
                    f"train {name} {amp} compiled",
                    functools.partial(check.train, name, amp, True, "compiled"),
                )
            if "plan" in wanted:
                report.run(
                    f"plan step 4x4 {amp} compiled", functools.partial(check.plan, amp, True, precisions[0])
                )
    torch.compile = real_compile  # type: ignore[assignment]
    print(report.summary(), flush=True)
    return 1 if any(c.status == "FAIL" for c in report.checks) else 0


if __name__ == "__main__":
    sys.exit(main())
