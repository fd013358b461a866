"""Every ``benchmarks/*.py`` answers ``--help``, and no benchmark or result file names a scratch or home folder.

One subprocess runs all the ``--help`` calls (each script as ``__main__`` via ``runpy``), so torch and flip_rl
are imported once; each script's exit status and output are checked on their own.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = sorted((ROOT / "benchmarks").glob("*.py"))
RESULTS = sorted((ROOT / "benchmarks" / "results").glob("*.md"))

HELP_ALL = r"""
import contextlib, io, json, runpy, sys, traceback
out = {}
for path in sys.argv[1:]:
    buf = io.StringIO()
    sys.argv = [path, "--help"]
    code = None
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            runpy.run_path(path, run_name="__main__")
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        code, buf = "raised", io.StringIO(traceback.format_exc())
    out[path] = {"code": code, "text": buf.getvalue()[-2000:]}
sys.__stdout__.write("\nHELP-JSON " + json.dumps(out) + "\n")
"""

# absolute paths a fresh clone does not have: scratch folders, the work tree of one machine, home folders
FORBIDDEN = re.compile(r"(?<![\w.])(/work/|/tmp\b|/home/|/root/|/Users/|~/)")


@pytest.fixture(scope="module")
def helps() -> dict[str, dict]:
    proc = subprocess.run(
        [sys.executable, "-c", HELP_ALL, *map(str, BENCHMARKS)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    line = next((x for x in proc.stdout.splitlines() if x.startswith("HELP-JSON ")), None)
    assert line is not None, f"rc {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return json.loads(line[len("HELP-JSON ") :])


def test_there_are_benchmarks_and_results():
    assert len(BENCHMARKS) >= 10 and RESULTS


@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda p: p.name)
def test_help_exits_zero(helps, script):
    got = helps[str(script)]
    assert got["code"] == 0, got["text"]
    assert "usage:" in got["text"], got["text"]


@pytest.mark.parametrize("path", BENCHMARKS + RESULTS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_scratch_or_home_paths(path):
    bad = [
        f"{path.name}:{i}: {line.strip()}"
        for i, line in enumerate(path.read_text().splitlines(), 1)
        if FORBIDDEN.search(line)
    ]
    assert not bad, "paths outside the repository:\n" + "\n".join(bad)
