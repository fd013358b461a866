"""The ``flip-rl`` command (also ``python -m flip_rl``): parses arguments and calls into the packages.

Each sub-command's implementation lives in its package; this file only declares the arguments.
Config-driven commands take ``--preset`` and trailing ``key=value`` overrides of :mod:`flip_rl.config`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from flip_rl.errors import InputError

# sub-command -> "module:function"; the function takes the parsed argparse.Namespace and returns an exit code.
_HANDLERS: dict[str, str] = {
    "collect": "flip_rl.rollouts.demos:cli_collect",
    "import": "flip_rl.data.hdf5:cli_import",
    "annotate": "flip_rl.annotate.pipeline:cli_annotate",
    "train": "flip_rl.trainers.dispatch:cli_train",
    "eval": "flip_rl.evaluation.dispatch:cli_eval",
    "viz": "flip_rl.viz.dispatch:cli_viz",
    "long-horizon": "flip_rl.planners.long_horizon:cli_long_horizon",
    "finetune": "flip_rl.rollouts.finetune:cli_finetune",
    "recover": "flip_rl.rollouts.recovery:cli_recover",
    "verify": "flip_rl.data.store:cli_verify",
    "export": "flip_rl.modules.export:cli_export",
}


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="tiny", help="named preset of flip_rl.config (tiny, cpu_hour, paper)")
    p.add_argument(
        "overrides", nargs="*", default=[], help="config overrides, key=value (e.g. action.train.steps=50)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flip-rl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    # -- collect (issue: foundation) ---------------------------------------------------------------
    p = sub.add_parser("collect", help="run scripted LIBERO experts and write LIBERO-format HDF5 demos")
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--task", type=int, nargs="+", default=[0], help="task ids (several allowed)")
    p.add_argument("--episodes", type=int, default=2, help="successful episodes per task")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--views", nargs="+", default=["agentview", "robot0_eye_in_hand"])
    p.add_argument("--init-state-offset", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="processes (one LIBERO env each)")
    p.add_argument("--out", required=True, help="output folder; writes <out>/<task>_demo.hdf5")
    _add_config_args(p)  # env.* and collect.* overrides, e.g. collect.backend=ray

    # -- import -----------------------------------------------------------------------------------
    p = sub.add_parser(
        "import", help="validate LIBERO HDF5 files (ours or official) and optionally re-render"
    )
    p.add_argument("paths", nargs="+", help="HDF5 files or folders of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--image-size", type=int, default=None, help="re-render at this size by replaying states")
    p.add_argument("--views", nargs="+", default=None, help="re-render these camera views")
    p.add_argument("--max-episodes", type=int, default=None)

    # -- annotate ---------------------------------------------------------------------------------
    p = sub.add_parser("annotate", help="track query points over demos and fill the clip store")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--hdf5", help="LIBERO HDF5 file or folder")
    src.add_argument("--video", help="an mp4 or a folder of frames (no simulator state)")
    p.add_argument("--language", default=None, help="instruction of a --video")
    p.add_argument("--tracker", choices=["sim", "opencv", "cotracker"], default="sim")
    p.add_argument("--cotracker-path", default=None, help="local torch.hub dir or checkpoint of CoTracker")
    p.add_argument("--grid", type=int, default=8)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--image-size", type=int, default=None, help="re-render demos at this size first")
    p.add_argument("--out", required=True, help="clip store directory")
    p.add_argument(
        "--no-wait", action="store_true", help="refuse at once if another process is writing the store"
    )

    # -- train / eval -----------------------------------------------------------------------------
    modules = ["autoencoder", "action", "dynamics", "value", "policy"]
    for name, help_ in (
        ("train", "train a module from the clip store"),
        ("eval", "evaluate a trained module"),
    ):
        p = sub.add_parser(name, help=help_)
        p.add_argument("module", choices=modules)
        p.add_argument("--store", required=name == "train", default=None, help="clip store directory")
        p.add_argument("--run-dir", default=None, help="where checkpoints and logs go (default: from config)")
        p.add_argument("--ckpt", default=None, help="checkpoint directory to evaluate / start from")
        p.add_argument("--suite", default=None, help="LIBERO suite (closed-loop eval; = env.suite)")
        p.add_argument("--tasks", type=int, nargs="+", default=None, help="task ids (= env.tasks)")
        p.add_argument(
            "--episodes", type=int, default=None, help="episodes per task (= eval.episodes_per_task)"
        )
        if name == "eval":
            p.add_argument(
                "--rollouts",
                default=None,
                help="eval value: closed-loop output (e.g. RUN/ladder) whose episode videos to score (ROC-AUC)",
            )
        _add_config_args(p)

    # -- viz --------------------------------------------------------------------------------------
    p = sub.add_parser("viz", help="pictures: flow overlays, value curves")
    p.add_argument("what", choices=["flows", "values"])
    p.add_argument("store", nargs="?", default=None)
    p.add_argument("--store", dest="store_opt", default=None)
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--ckpt", default=None)
    p.add_argument("--out", required=True, help="output .mp4 or .png")

    # -- long-horizon -----------------------------------------------------------------------------
    p = sub.add_parser(
        "long-horizon", help="long-horizon video plans from held-out demos, compared with the real video"
    )
    p.add_argument("--ckpt-dir", required=True)
    p.add_argument("--store", required=True)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--out", default=None)
    _add_config_args(p)

    # -- finetune ---------------------------------------------------------------------------------
    p = sub.add_parser("finetune", help="collect with the agent → annotate → fine-tune, for R rounds")
    p.add_argument("--store", required=True)
    p.add_argument("--ckpt-dir", required=True)
    p.add_argument("--rounds", type=int, default=1)
    _add_config_args(p)

    # -- recover --------------------------------------------------------------------------------
    p = sub.add_parser("recover", help="the policy acts, the scripted expert takes over: recovery demos")
    p.add_argument("--ckpt", required=True, help="policy checkpoint (run dir, ckpt/ or a pretrained dir)")
    p.add_argument("--out", required=True, help="output folder of the recovery demos (LIBERO HDF5)")
    p.add_argument("--tasks", type=int, nargs="+", required=True, help="task ids")
    p.add_argument("--init-states", required=True, help="the policy's start states, e.g. 0-29 (not eval's)")
    p.add_argument("--per-episode", type=int, default=2, help="takeover states per policy episode")
    p.add_argument("--min-step", type=int, default=10, help="no takeover before this step")
    p.add_argument(
        "--window",
        default="before_lift",
        help="where takeovers are spread: before_lift (the first lift) or whole_episode (carries too)",
    )
    p.add_argument("--workers", type=int, default=1, help="env processes (policy episodes and expert runs)")
    _add_config_args(p)

    # -- verify -----------------------------------------------------------------------------------
    p = sub.add_parser("verify", help="check every episode of a clip store against its checksums")
    p.add_argument("store", help="clip store directory")
    p.add_argument(
        "--drop", action="store_true", help="drop the damaged episodes (the others stay as they are)"
    )
    p.add_argument(
        "--record-missing",
        action="store_true",
        help="record checksums for episodes written before checksums existed (as their files are now)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    # -- export -----------------------------------------------------------------------------------
    p = sub.add_parser("export", help="a trained module's EMA weights as a pretrained directory")
    p.add_argument("module", choices=["autoencoder", "action", "dynamics", "value", "policy"])
    p.add_argument("--ckpt", required=True, help="the module's run dir, ckpt/ or step_* dir")
    p.add_argument("--out", required=True, help="the pretrained directory to write")
    p.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    return parser


def _resolve(spec: str) -> Callable[[argparse.Namespace], int]:
    module, func = spec.split(":")
    return getattr(importlib.import_module(module), func)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value overrides may come anywhere on the line (before or after the options)
    if extra and hasattr(args, "overrides") and all("=" in e and not e.startswith("-") for e in extra):
        args.overrides = list(args.overrides) + extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    handler = _resolve(_HANDLERS[args.command])
    try:
        return int(handler(args) or 0)
    except (FileNotFoundError, InputError) as e:
        # bad input: one clear line naming it, no traceback
        print(f"flip-rl {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
