"""No function imports a flip_rl module except the few listed here: imports go at the top of the module.

A function-level import of the package's own code mostly dodged an import cycle or a layer; the layers of
pyproject.toml [tool.importlinter] now say what may import what, so such an import needs a reason, written
next to its entry below. ``importlib.import_module`` calls inside functions count too. Third-party imports
(optional or heavy dependencies such as LIBERO, robosuite, ray, sentence-transformers) may stay local.
"""

from __future__ import annotations

import ast
from pathlib import Path

import flip_rl

PACKAGE = Path(flip_rl.__file__).parent

# (file relative to flip_rl/, enclosing function) -> why the import stays inside it
ALLOWED: dict[tuple[str, str], str] = {
    ("cli.py", "_resolve"): "the command table imports one sub-command's package, so --help imports none",
    ("data/__init__.py", "__getattr__"): "lazy re-export: importing the data schema alone loads no TorchRL",
    ("envs/__init__.py", "__getattr__"): "lazy re-export: import flip_rl.envs registers gym ids, no TorchRL",
    ("trainers/dispatch.py", "cli_train"): "flip-rl train MODULE: the trainer named on the command line",
    ("trainers/dispatch.py", "cli_eval"): "flip-rl eval MODULE: the trainer named on the command line",
    ("viz/dispatch.py", "cli_viz"): "flip-rl viz WHAT: the viz module named on the command line",
    ("rollouts/finetune.py", "_continue_training"): "the trainer of each module the finetune config names",
}


def _imported(node: ast.AST) -> list[str]:
    """The modules a node imports: import statements, and importlib.import_module calls (a dynamic name
    counts as flip_rl's when its literal part starts with ``flip_rl``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom):
        return [("." * node.level) + (node.module or "")]
    if isinstance(node, ast.Call) and ast.unparse(node.func) in ("importlib.import_module", "import_module"):
        if node.args:
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                return [arg.value]
            if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
                return [str(arg.values[0].value)]
            return ["flip_rl.<dynamic>"]  # a name built elsewhere: assume the worst
    return []


def _is_own(module: str) -> bool:
    return module.startswith(".") or module == "flip_rl" or module.startswith("flip_rl.")


def _visit(node: ast.AST, rel: str, func: str | None, found: list[tuple[str, int, str, str]]) -> None:
    for child in ast.iter_child_nodes(node):
        if func is not None:
            found.extend((rel, child.lineno, func, m) for m in _imported(child) if _is_own(m))
        inner = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
        _visit(child, rel, inner, found)


def function_level_imports() -> list[tuple[str, int, str, str]]:
    """(file, line, function, module) of every flip_rl import inside a function of the package."""
    found: list[tuple[str, int, str, str]] = []
    for path in sorted(PACKAGE.rglob("*.py")):
        _visit(
            ast.parse(path.read_text(), filename=str(path)), path.relative_to(PACKAGE).as_posix(), None, found
        )
    return found


def test_no_function_imports_the_package_outside_the_allowlist():
    bad = [
        f"flip_rl/{f}:{line} in {func}(): {m}"
        for f, line, func, m in function_level_imports()
        if (f, func) not in ALLOWED
    ]
    assert not bad, (
        "move these imports to the top of their module (or fix the cycle they dodge):\n" + "\n".join(bad)
    )


def test_every_allowlist_entry_is_still_needed():
    """An entry whose import went away is removed, so the list stays the exact set of exceptions."""
    used = {(f, func) for f, _, func, _ in function_level_imports()}
    assert set(ALLOWED) - used == set(), "remove these entries from ALLOWED"
    assert all(reason.strip() for reason in ALLOWED.values())


def test_the_walk_sees_function_imports():
    """The checker finds a plain, a from- and an importlib import of flip_rl in a function."""
    src = "def f():\n    import flip_rl.io\n    from flip_rl import errors\n    importlib.import_module(f'flip_rl.{x}')\n"
    mods = [m for n in ast.walk(ast.parse(src)) for m in _imported(n)]
    assert mods == ["flip_rl.io", "flip_rl", "flip_rl."]


def _module_name(rel: str) -> str:
    """``viz/plan_video.py`` -> ``flip_rl.viz.plan_video`` (a package's ``__init__.py`` -> the package)."""
    parts = ["flip_rl", *rel.removesuffix(".py").split("/")]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(node: ast.ImportFrom, rel: str) -> str:
    """The module an import-from names, relative imports resolved against the file ``rel``."""
    if not node.level:
        return node.module or ""
    package = _module_name(rel).split(".")
    if not rel.endswith("__init__.py"):
        package = package[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_module(name: str) -> bool:
    """Whether ``flip_rl.a.b`` names a module or package of flip_rl (not a function or class in one)."""
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports_across_modules(files: dict[str, str]) -> list[str]:
    """``flip_rl/<file>:<line>: <module>.<name>`` for each private name (a leading underscore, not a dunder)
    that a file of ``files`` (path relative to flip_rl/ -> source) takes from another flip_rl module: as
    ``from flip_rl.x import _name``, or as ``x._name`` on a flip_rl module it imported."""
    found = []
    for rel, source in files.items():
        here = _module_name(rel)
        modules: dict[str, str] = {}  # local name -> the flip_rl module it is bound to
        tree = ast.parse(source, filename=rel)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if _is_own(a.name):
                        modules[a.asname or a.name] = a.name
            elif isinstance(node, ast.ImportFrom):
                module = _absolute(node, rel)
                if not _is_own(module):
                    continue
                for a in node.names:
                    if _private(a.name) and module != here:
                        found.append(f"flip_rl/{rel}:{node.lineno}: from {module} import {a.name}")
                    elif _is_module(f"{module}.{a.name}"):
                        modules[a.asname or a.name] = f"{module}.{a.name}"
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr):
                owner = ast.unparse(node.value)
                module = modules.get(owner) or (owner if owner in modules.values() else None)
                if module is not None and module != here:
                    found.append(f"flip_rl/{rel}:{node.lineno}: {module}.{node.attr}")
    return found


def test_no_module_takes_a_private_name_from_another():
    """A name used across modules is public (no leading underscore, documented); a private one stays in its
    module, so renaming or removing it breaks nothing elsewhere."""
    files = {p.relative_to(PACKAGE).as_posix(): p.read_text() for p in sorted(PACKAGE.rglob("*.py"))}
    bad = private_imports_across_modules(files)
    assert not bad, "make these public in the module that defines them (or move them):\n" + "\n".join(bad)


def test_the_private_name_check_sees_each_form():
    """From-imports (absolute and relative) and attribute access on an imported module are caught; a
    module's own private names, dunders and other packages' private names are not."""
    files = {
        "evaluation/a.py": (
            "from flip_rl.viz.plan_video import _hwc, draw_tracks\n"
            "from ..viz import media\n"
            "import flip_rl.io as fio\n"
            "from . import closed_loop\n"
            "from torch import _C\n"
            "from flip_rl import __version__\n"
            "import flip_rl.viz.flows\n"
            "x = media._private(1) + fio._lock + closed_loop._env + _C._own + flip_rl.viz.flows._f\n"
            "def _mine():\n    return _mine.__name__\n"
        ),
        "viz/__init__.py": "from .media import _helper\n",
    }
    assert sorted(private_imports_across_modules(files)) == [
        "flip_rl/evaluation/a.py:1: from flip_rl.viz.plan_video import _hwc",
        "flip_rl/evaluation/a.py:8: flip_rl.evaluation.closed_loop._env",
        "flip_rl/evaluation/a.py:8: flip_rl.io._lock",
        "flip_rl/evaluation/a.py:8: flip_rl.viz.flows._f",
        "flip_rl/evaluation/a.py:8: flip_rl.viz.media._private",
        "flip_rl/viz/__init__.py:1: from flip_rl.viz.media import _helper",
    ]
