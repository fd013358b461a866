"""Pool closed-loop evaluation runs (``flip-rl eval policy``, the recipe's ``eval`` stage) into one success table.

    python benchmarks/closed_loop_table.py --run fv RUN/eval                     # one recipe run's eval stage
    python benchmarks/closed_loop_table.py --run dp EVAL_DP --run f EVAL_F0 EVAL_F20 --out table.md

RUN is a recipe run directory (``python recipes/flip_libero.py run_dir=RUN``: its ``eval/`` holds the
closed-loop results); EVAL_* are ``--run-dir`` folders of ``flip-rl eval policy``.

Each ``--run NAME PATH...`` names a row and the eval output directories (or their ``episodes.jsonl`` /
``closed_loop.json`` files) whose episodes it pools, e.g. one directory per init-state offset. The pooling and
the columns are :mod:`flip_rl.evaluation.ladder_table`'s (its docstring says what each column holds).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flip_rl.evaluation.ladder_table import (
    COLUMNS,
    POOLED_FIELDS,
    RESULT_FILE,
    load_run,
    load_runs,
    row_cells,
    table,
)

__all__ = ["COLUMNS", "POOLED_FIELDS", "RESULT_FILE", "load_run", "load_runs", "main", "row_cells", "table"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", nargs="+", action="append", required=True, metavar=("NAME", "PATH"))
    p.add_argument("--out", default=None, help="write the table here (markdown) as well as printing it")
    args = p.parse_args(argv)
    runs = {r[0]: r[1:] for r in args.run}
    text = table(runs)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
