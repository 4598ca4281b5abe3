"""The package's import graph: no cycles, no upward imports, no module over 600 lines.

Walks every module of ``annotator/`` with ``ast`` (imports inside functions and ``TYPE_CHECKING``
blocks included) and resolves each import to the package module it names.
"""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

PACKAGE = ROOT / "annotator"
MAX_LINES = 600
# Layers that must never reach into the stage adapters (the stages call them, not the reverse).
BELOW_STAGES = ("annotator.perception", "annotator.cot", "annotator.train")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules ``path`` imports (anywhere in the file); ``from pkg import mod`` counts as ``pkg.mod``."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    out: set[str] = set()

    def add(target: str) -> None:
        # the longest known prefix: 'annotator.shards.columns.X' -> the module that defines X
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target:
            out.add(target)

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("annotator"):
                    add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("annotator"):
                continue
            for alias in node.names:
                full = f"{mod}.{alias.name}"
                add(full if full in known else mod)
    out.discard(name)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (a list of modules, first == last), or None.

    A package's ``__init__`` importing its own submodules is not a cycle of concern when the submodule
    does not import the ``__init__`` back; edges from a module to its own parent package's
    ``__init__`` are kept (they are real)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(g.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(g):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_the_walker_sees_function_level_and_relative_imports(tmp_path: Path) -> None:
    src = tmp_path / "annotator" / "perception" / "x.py"
    src.parent.mkdir(parents=True)
    src.write_text("def f():\n    from annotator.stages import graph\n    from ..cot import record\n")
    known = {"annotator.stages.graph", "annotator.stages", "annotator.cot.record", "annotator.cot",
             "annotator.perception.x"}
    assert imports_of("annotator.perception.x", src, known) == {"annotator.stages.graph", "annotator.cot.record"}
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle() -> None:
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_lower_layers_never_import_the_stages() -> None:
    bad = sorted(
        f"{n} imports {m}"
        for n, deps in graph().items()
        if n.startswith(BELOW_STAGES)
        for m in deps
        if m == "annotator.stages" or m.startswith("annotator.stages.")
    )
    assert not bad, "\n".join(bad)


def test_no_module_over_600_lines() -> None:
    long = {n: len(p.read_text().splitlines()) for n, p in modules().items()}
    assert not {n: k for n, k in long.items() if k > MAX_LINES}
