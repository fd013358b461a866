"""FLIP on LIBERO, end to end: collect → annotate → train the five modules → long horizon → evaluate → report.

    python recipes/flip_libero.py                                   # tiny preset, CPU only
    python recipes/flip_libero.py preset=paper data.hdf5=/data/libero_10   # official LIBERO files, GPU
    python recipes/flip_libero.py stages=[train_action,eval] action.train.steps=100
    python recipes/flip_libero.py run_dir=RUN stages=[train_ladder_policies,ladder] ladder.episodes_per_task=20

Everything lands in ``run_dir`` (config.json, demos/, store/, one folder per module with ckpt/ and logs/,
stages/<stage>.json, report.md). A rerun skips finished stages and resumes interrupted training from its
last checkpoint. The acting ladder's stages (``train_ladder_policies``, ``ladder``; rows in ``ladder.rows``)
run only when named in ``stages``: one policy per variant in policy_<variant>/, the rows in ladder/<row>/
(resumed episode by episode), the table in ladder/ladder.md and ladder.json. Overrides are ``key=value``
pairs of :mod:`flip_rl.config` (plus ``preset`` and ``stages``).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from flip_rl.config import FlipConfig, apply_threads, config_to_dict, load_config
from flip_rl.errors import InputError
from flip_rl.evaluation.ladder_rows import ordered_rows
from flip_rl.io import write_text_atomic

RECIPE_CONFIG = Path(__file__).with_name("config.yaml")

# stages renamed since a run was made: new name -> old name. A run dir written before the rename holds
# stages/<old>.json, which counts as the finished stage; the old name is refused on the command line.
RENAMED_STAGES = {"long_horizon": "plan"}


class Run:
    """The run directory and the bookkeeping of finished stages."""

    def __init__(self, cfg: FlipConfig):
        self.cfg = cfg
        self.dir = Path(cfg.run_dir)
        self.stages_dir = self.dir / "stages"

    @property
    def demos(self) -> Path:
        return Path(self.cfg.data.hdf5) if self.cfg.data.hdf5 else self.dir / "demos"

    @property
    def store(self) -> Path:
        return self.dir / self.cfg.data.store  # an absolute data.store points outside the run

    def module_dir(self, name: str) -> Path:
        return self.dir / name

    def stage_file(self, stage: str) -> Path:
        """``stages/<stage>.json``, or the file of the stage's old name where only that one exists."""
        path = self.stages_dir / f"{stage}.json"
        if not path.exists() and stage in RENAMED_STAGES:
            old = self.stages_dir / f"{RENAMED_STAGES[stage]}.json"
            if old.exists():
                return old
        return path

    def done(self, stage: str) -> dict[str, Any] | None:
        path = self.stage_file(stage)
        return json.loads(path.read_text()) if path.exists() else None

    def finish(self, stage: str, result: dict[str, Any]) -> None:
        write_text_atomic(self.stages_dir / f"{stage}.json", json.dumps(result, indent=2, default=str))


# -- stages ----------------------------------------------------------------------------------------
def stage_collect(run: Run) -> dict[str, Any]:
    from flip_rl.rollouts.demos import collect_demos

    cfg = run.cfg
    if cfg.data.hdf5:
        return {"skipped": f"using LIBERO files in {cfg.data.hdf5}", "where": cfg.data.hdf5}
    files = collect_demos(
        suite=cfg.env.suite,
        tasks=list(cfg.env.tasks),
        episodes=cfg.collect.episodes_per_task,
        image_size=cfg.env.image_size,
        views=list(cfg.env.views),
        out=run.demos,
        init_state_offset=cfg.collect.init_state_offset,
        workers=cfg.collect.workers,
        env_cfg=cfg.env,
        collect_cfg=cfg.collect,
    )
    import h5py

    demos = 0
    for f in files:
        with h5py.File(f, "r") as h:
            demos += int(h["data"].attrs.get("num_demos", len(h["data"])))
    made = f"{demos} expert demos of {len(files)} task(s)"
    return {"where": str(run.demos), "made": made, "demos": demos, "files": [str(f) for f in files]}


def stage_annotate(run: Run) -> dict[str, Any]:
    from flip_rl.annotate.pipeline import annotate_hdf5

    cfg = run.cfg
    report = annotate_hdf5([run.demos], run.store, cfg.annotate, cfg.data, image_size=cfg.env.image_size)
    made = f"{report.added} episodes ({report.frames} frames) annotated by the {cfg.annotate.tracker} tracker"
    if report.skipped:
        made += f", {report.skipped} already in the store"
    return {"where": str(run.store), "made": made, **_plain(report)}


def _train_stage(name: str) -> Callable[[Run], dict[str, Any]]:
    def stage(run: Run) -> dict[str, Any]:
        import importlib

        trainer = importlib.import_module(f"flip_rl.trainers.{name}")
        result = trainer.train(run.cfg, str(run.store), str(run.module_dir(name)))
        result = {k: v for k, v in result.items() if k not in ("history", "config")}
        made = f"{name} checkpoint at step {result.get('steps')}"
        if result.get("first_loss") is not None and result.get("last_loss") is not None:
            made += f" (loss {result['first_loss']:.4g} -> {result['last_loss']:.4g})"
        return {"where": str(run.module_dir(name) / "ckpt"), "made": made, **_plain(result)}

    stage.__name__ = f"stage_train_{name}"
    stage.__doc__ = f"Train the {name} module on the store (resumes from its last checkpoint)."
    return stage


def _ladder_rollouts(run: Run) -> tuple[Any, str | None]:
    """The value's rollout scorer over the run's ``ladder/`` episodes, or None and why not."""
    from flip_rl.evaluation.value_rollouts import check_rollout_counts, read_rollouts, rollout_scorer

    ladder = run.dir / "ladder"
    if not ladder.is_dir():
        return None, "no ladder/ in the run (the ladder stages are opt-in)"
    try:
        check_rollout_counts(read_rollouts(ladder))
    except InputError as err:
        return None, str(err)
    return rollout_scorer(ladder), None


def stage_evaluate_modules(run: Run) -> dict[str, Any]:
    """Offline metrics of each trained module on held-out episodes (ADE/LTDR, PSNR/SSIM, value curves), and
    the world model's targets (one line per module in ``target_lines``; the value's rollout ROC-AUC when
    the run's ``ladder/`` holds at least 10 successful and 10 failed episodes with videos)."""
    import importlib

    from flip_rl.metrics.targets import targets_line

    # the run's policy, else the acting ladder's (policy_<variant>/); neither: "policy", which names it missing
    policies = [d.name for d in (run.module_dir("policy"), *sorted(run.dir.glob("policy_*"))) if d.is_dir()]
    scorer, no_rollouts = _ladder_rollouts(run)
    out = {}
    for name in ("action", "dynamics", "value", *(policies or ["policy"])):
        trainer = importlib.import_module(f"flip_rl.trainers.{name.split('_')[0]}")
        mdir = run.module_dir(name)
        extra = {"rollout_scores": scorer} if name == "value" and scorer is not None else {}
        out[name] = _plain(
            trainer.evaluate(run.cfg, str(run.store), str(mdir / "ckpt"), out_dir=str(mdir), **extra)
        )
    a, d, v, p = out["action"], out["dynamics"], out["value"], out[(policies or ["policy"])[0]]
    targets = {m: out[m].get("targets", []) for m in ("action", "dynamics", "value")}
    met = ", ".join(f"{m} {sum(t['met'] for t in ts)}/{len(ts)}" for m, ts in targets.items())
    made = (
        f"held-out metrics: action ADE {a.get('ade_moving', float('nan')):.2f} px (moving points), "
        f"dynamics PSNR {d.get('psnr_mean', float('nan')):.2f} dB (copy-last {d.get('copy_psnr_mean', float('nan')):.2f}), "
        f"value Spearman {v.get('spearman', float('nan')):.2f}, policy action MSE {p.get('action_mse', float('nan')):.4f}; "
        f"targets met: {met}"
    )
    lines = [targets_line(m, ts) for m, ts in targets.items()]
    extra_out = {} if no_rollouts is None else {"rollout_auc_skipped": no_rollouts}
    return {"where": str(run.dir), "made": made, **out, "target_lines": lines, **extra_out}


def stage_long_horizon(run: Run) -> dict[str, Any]:
    """Long-horizon video plans of the world model from held-out demos, scored against the real video."""
    from flip_rl.data.store import ClipStore
    from flip_rl.planners.factory import load_world_model
    from flip_rl.planners.long_horizon import evaluate_long_horizon

    cfg = run.cfg
    store = ClipStore.open(run.store, history=cfg.data.history)
    wm = load_world_model(run.dir, cfg.planner, cfg.device)
    out = run.dir / "plan_eval"
    results = evaluate_long_horizon(wm, store, cfg, cfg.eval.plan_episodes, out)
    summary = _plain(results["summary"])
    made = f"long-horizon plans of {len(results['episodes'])} held-out episode(s), PSNR " + ", ".join(
        f"{m} {r['psnr']:.2f} dB" for m, r in summary.items()
    )
    # the per-planning-step PSNR curves stay in plan_eval/metrics.json; the stage keeps the means
    summary = {m: {k: v for k, v in r.items() if not k.startswith("psnr_step")} for m, r in summary.items()}
    return {"where": str(out), "made": made, "summary": summary}


def stage_eval(run: Run) -> dict[str, Any]:
    from flip_rl.evaluation.closed_loop import evaluate_closed_loop

    out = run.dir / "eval"
    # every finished episode is in eval/episodes.jsonl at once: a rerun of an interrupted stage continues
    result = evaluate_closed_loop(run.cfg, run.module_dir("policy") / "ckpt", run.dir, out_dir=out)
    lo, hi = result["ci95"]
    made = (
        f"closed-loop success {result['successes']}/{result['episodes']} ({result['success_rate']:.0%}, "
        f"95% CI {lo:.0%}-{hi:.0%}) of the {result['variant']} policy; videos in {out / 'videos'}"
    )
    if result.get("resumed"):
        made += f" ({result['resumed']} episodes from the interrupted run before)"
    result = {
        k: v for k, v in result.items() if k != "per_episode"
    }  # per-episode rows: eval/closed_loop.json
    return {"where": str(out), "made": made, **_plain(result)}


def stage_train_ladder_policies(run: Run) -> dict[str, Any]:
    """Train one policy per variant the ladder's rows need into ``policy_<variant>/`` (the run's policy config
    but the variant; each resumes from its last checkpoint)."""
    import copy

    from flip_rl.evaluation.ladder_rows import row_variants
    from flip_rl.trainers import policy as policy_trainer

    cfg = run.cfg
    variants = row_variants(ordered_rows(list(cfg.ladder.rows)))
    out: dict[str, Any] = {}
    for variant in variants:
        vcfg = copy.deepcopy(cfg)
        vcfg.policy.variant = variant
        result = policy_trainer.train(vcfg, str(run.store), str(run.module_dir(f"policy_{variant}")))
        out[variant] = {
            k: v for k, v in _plain(result).items() if k in ("steps", "first_loss", "last_loss", "ckpt")
        }
    made = f"ladder policies {', '.join(variants)}" if variants else "no ladder row acts with a policy"
    return {"where": str(run.dir), "made": made, "policies": out}


def stage_ladder(run: Run) -> dict[str, Any]:
    """The acting ladder: each row of ``ladder.rows`` into ``ladder/<row>/``, the table in ``ladder/ladder.md``."""
    from flip_rl.evaluation.ladder import run_ladder

    result = run_ladder(run.cfg, run.dir)
    rows = {r["name"]: f"{r['successes']}/{r['episodes']}" for r in result["rows"]}
    made = "the acting ladder: " + ", ".join(f"{name} {k}" for name, k in rows.items())
    where = run.dir / "ladder" / "ladder.md"
    return {"where": str(where), "made": made, "successes": rows, "skipped": result["skipped"]}


def stage_report(run: Run) -> dict[str, Any]:
    from flip_rl.viz.report import write_report

    path = write_report(run.dir)
    return {"where": str(path), "made": "the run report (metric tables, plots, videos)"}


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested dict as {"a.b.c": value}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _plain(obj: Any) -> Any:
    """Dataclasses / tensors / paths → JSON-able values."""
    import dataclasses

    import torch

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _plain(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return obj


STAGES: dict[str, Callable[[Run], dict[str, Any]]] = {
    "collect": stage_collect,
    "annotate": stage_annotate,
    "train_autoencoder": _train_stage("autoencoder"),
    "train_action": _train_stage("action"),
    "train_dynamics": _train_stage("dynamics"),
    "train_value": _train_stage("value"),
    "train_policy": _train_stage("policy"),
    "evaluate_modules": stage_evaluate_modules,
    "long_horizon": stage_long_horizon,
    "eval": stage_eval,
    "report": stage_report,
    "train_ladder_policies": stage_train_ladder_policies,
    "ladder": stage_ladder,
}
ALL_STAGES = OmegaConf.load(RECIPE_CONFIG).stages  # the default run's
OPTIONAL_STAGES = OmegaConf.load(RECIPE_CONFIG).optional_stages  # run only when named in stages=[...]
KNOWN_STAGES = [*ALL_STAGES, *OPTIONAL_STAGES]


# -- entry point -----------------------------------------------------------------------------------
def parse_args(argv: list[str]) -> tuple[FlipConfig, list[str]]:
    """``preset=``, ``stages=[...]`` and config overrides → (config, stages). Bad input raises InputError."""
    recipe = OmegaConf.load(RECIPE_CONFIG)
    preset, stages, overrides = recipe.preset, None, []
    for arg in argv:
        if "=" not in arg:
            raise InputError(f"argument {arg!r} is not of the form key=value (e.g. preset=paper)")
        key, value = arg.split("=", 1)
        if key == "preset":
            preset = value
        elif key == "stages":
            stages = list(OmegaConf.from_dotlist([f"s={value}"]).s)
        else:
            overrides.append(arg)
    if stages is None:  # the preset's own stages, else the recipe's
        stages = list(recipe.get("preset_stages", {}).get(preset, recipe.stages))
    cfg = load_config(preset, overrides)
    if preset != "tiny" and not any(o.startswith("run_dir=") for o in overrides):
        cfg.run_dir = f"runs/{preset}"
    renamed = {old: new for new, old in RENAMED_STAGES.items()}
    for s in stages:
        if s in renamed:
            raise InputError(f"stage {s!r} is now called {renamed[s]!r}; expected some of {KNOWN_STAGES}")
    unknown = [s for s in stages if s not in KNOWN_STAGES]
    if unknown:
        raise InputError(f"unknown stage(s) {unknown}; expected some of {KNOWN_STAGES}")
    if cfg.data.hdf5 and not Path(cfg.data.hdf5).exists():
        raise InputError(f"data.hdf5={cfg.data.hdf5}: no such file or folder (expected LIBERO HDF5 demos)")
    return cfg, stages


def check_run_dir(run: Run) -> None:
    """A run directory made with another config is refused before any long work starts."""
    saved = run.dir / "config.json"
    current = config_to_dict(run.cfg)
    if saved.exists():
        previous = _flat(json.loads(saved.read_text()))
        now, defaults = _flat(current), _flat(config_to_dict(load_config(run.cfg.preset)))
        diffs = [
            f"{k}: the run has {previous.get(k, '<missing>')!r}, now {now.get(k, '<missing>')!r}"
            for k in sorted(set(previous) | set(now))
            if not k.startswith(("stages", "eval.", "ladder."))
            and previous.get(k, "<missing>") != now.get(k, "<missing>")
            # a field added to the config since the run was made, left at its default, is no difference
            and not (k not in previous and now.get(k) == defaults.get(k))
        ]
        if diffs:
            raise InputError(
                f"run_dir {run.dir} was made with another config ({len(diffs)} differences, e.g. {diffs[0]}); "
                "use another run_dir=... or delete it"
            )
    run.dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(saved, json.dumps(current, indent=2))


MODULES = ("autoencoder", "action", "dynamics", "value", "policy")


def check_inputs(run: Run) -> None:
    """Refuse, before any long work starts, what a later stage would trip over: a named file or folder that
    does not exist, a store of another shape than the config's, a module checkpoint of another config, an
    evaluation from the init states the demos are collected from."""
    from flip_rl.evaluation.train_states import check_train_eval_states

    cfg = run.cfg
    check_train_eval_states(cfg)
    paths = {
        "dynamics.autoencoder_ckpt": cfg.dynamics.autoencoder_ckpt,
        "autoencoder.pretrained_path": cfg.autoencoder.pretrained_path,
        "value.pretrained_path": cfg.value.pretrained_path,
        "annotate.cotracker_path": cfg.annotate.cotracker_path,
    }
    if cfg.data.language_encoder != "minilm" and not cfg.data.language_encoder.startswith("hash:"):
        paths["data.language_encoder"] = cfg.data.language_encoder
    for key, value in paths.items():
        if value and not Path(value).exists():
            raise InputError(f"{key}={value}: no such file or folder")
    ordered_rows(list(cfg.ladder.rows))  # an unknown row name: refused before any stage runs
    if cfg.ladder.episodes_per_task < 1:
        raise InputError(f"ladder.episodes_per_task={cfg.ladder.episodes_per_task}; expected >= 1")
    store_doc = run.store / "store.json"
    if store_doc.exists():
        meta = json.loads(store_doc.read_text()).get("meta", {})
        expected = {
            "image_size": cfg.env.image_size,
            "views": list(cfg.env.views),
            "grid": cfg.annotate.grid,
            "horizon": cfg.annotate.horizon,
        }
        diffs = [
            f"{k}: store has {meta.get(k)!r}, config says {v!r}"
            for k, v in expected.items()
            if meta.get(k) != v
        ]
        if diffs:
            raise InputError(
                f"store {run.store} has another shape than the config ({'; '.join(diffs)}); "
                "use another data.store=... or matching env/annotate settings"
            )
    from flip_rl.trainers.checkpoint import read_meta

    sections = {name: config_to_dict(getattr(cfg, name)) for name in MODULES}
    for name in MODULES:
        ckpt = run.module_dir(name) / "ckpt"
        if not (ckpt / "latest").exists():
            continue
        saved = read_meta(ckpt).get("config", {}).get(name, {})
        current = sections[name]
        diffs = [
            f"{name}.{k}: checkpoint has {v!r}, config says {current[k]!r}"
            for k, v in saved.items()
            if k in current and k != "train" and current[k] != v
        ]
        if diffs:
            raise InputError(
                f"checkpoint {ckpt} was written for another config ({diffs[0]}"
                + (f" and {len(diffs) - 1} more" if len(diffs) > 1 else "")
                + f"); delete {run.module_dir(name)} to retrain, or use the config it was made with"
            )


def main(argv: list[str] | None = None) -> int:
    try:
        cfg, stages = parse_args(sys.argv[1:] if argv is None else argv)
        run = Run(cfg)
        check_inputs(run)
        check_run_dir(run)
    except InputError as e:
        print(f"flip_libero: error: {e}", file=sys.stderr)
        return 2
    apply_threads(cfg)
    print(f"flip_libero: preset={cfg.preset} run_dir={run.dir} stages={stages}")
    for stage in stages:
        if run.done(stage) is not None:
            print(f"[{stage}] done already, skipped ({run.stage_file(stage)})")
            continue
        if stage not in STAGES:
            print(f"[{stage}] not available in this version of the recipe, skipped")
            continue
        t0 = time.perf_counter()
        try:
            result = STAGES[stage](run)
        except InputError as e:
            print(f"flip_libero: error in stage {stage}: {e}", file=sys.stderr)
            return 2
        result["seconds"] = round(time.perf_counter() - t0, 1)
        run.finish(stage, result)
        print(
            f"[{stage}] made {result.get('made', '')} -> {result.get('where', '')} in {result['seconds']} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
