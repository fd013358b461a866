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
