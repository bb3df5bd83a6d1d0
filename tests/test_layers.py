"""The import graph between pepperq's parts follows the layering of ../shared/STYLE.md and has no cycle.

Every module is parsed (imports inside functions count too: a lazy import is still a dependency), each
``pepperq.<part>`` it imports is an edge, and the parts must import only parts of a lower layer
(or themselves). Within ``pepperq.track`` no two modules import each other, directly or round about.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import pepperq

ROOT = Path(pepperq.__file__).resolve().parent

#: Layer of each part: a part may import only parts of a strictly lower layer (and itself).
LAYERS = {
    "types": 0, "config": 0, "resources": 0, "argtypes": 0,
    "capture": 1, "store": 1,
    "simulate": 2, "detect": 2, "track": 2,
    "evaluate": 3, "report": 3,
    "pipeline": 4,
    "cli": 5,
    "__main__": 6,  # python -m pepperq: runs the command line
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The ``pepperq...`` modules a file imports, anywhere in it (relative imports resolved).

    ``from package import submodule`` depends on the submodule, not on the package's ``__init__``.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path).rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            subs = {f"{mod}.{a.name}" for a in node.names}
            found.update(s for s in subs if s in modules)
            if not subs <= modules:
                found.add(mod)
    return {m for m in found if m == "pepperq" or m.startswith("pepperq.")}


def _part(module: str) -> str | None:
    bits = module.split(".")
    return bits[1] if len(bits) > 1 else None


def module_graph() -> dict[str, set[str]]:
    """Module -> the pepperq modules (that exist) it imports."""
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}
    return {name: {m for m in _imports(path, set(files)) if m in files and m != name} for name, path in files.items()}


def part_graph() -> dict[str, set[str]]:
    """Part (``types``, ``track``, ...) -> the other parts it imports."""
    out: dict[str, set[str]] = {}
    for mod, deps in module_graph().items():
        src = _part(mod)
        if src is None:
            continue
        out.setdefault(src, set()).update(p for p in map(_part, deps) if p not in (None, src))
    return out


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path (first == last), or ``None``."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_cycle_finder_finds_a_cycle_and_accepts_a_dag():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_every_part_has_a_layer():
    assert set(part_graph()) <= set(LAYERS), f"parts without a layer: {sorted(set(part_graph()) - set(LAYERS))}"


def test_parts_import_only_lower_layers():
    wrong = sorted(f"{src} -> {dst}" for src, deps in part_graph().items() for dst in deps
                   if LAYERS[dst] >= LAYERS[src])
    assert wrong == [], f"imports against the layering {LAYERS}: {wrong}"


def test_no_cycle_between_parts():
    assert _cycle(part_graph()) is None


@pytest.mark.parametrize("part", ["track", "evaluate", "detect", "capture", "store", "report", "simulate"])
def test_no_cycle_between_modules_of_a_part(part):
    graph = {m: {d for d in deps if _part(d) == part} for m, deps in module_graph().items() if _part(m) == part}
    # a package's __init__ re-exports its modules; an edge back into it from one of them is the cycle to catch
    assert _cycle(graph) is None
