"""The import graph of world/, agents/ and fleet/: layered, and free of cycles."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("world", "agents", "fleet")
LAYER = {"world": 0, "agents": 1, "fleet": 2}  # a package imports only from its own layer or below


def _module_name(path: Path) -> str:
    """The dotted module name of a source file under ROOT (a package's ``__init__`` is the package)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    """Every module of the three packages, by dotted name."""
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of dotted ``name`` that is one of ``modules`` (``None``: not ours)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in modules:
            return cand
    return None


def _imports(mod: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``mod`` imports anywhere in its body (module, function or class level)."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            names = [f"{base}.{a.name}" for a in node.names]  # a submodule, else an attribute of ``base``
        for name in names:
            target = _resolve(name, modules)
            if target is not None and target != mod:
                out.add(target)
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports."""
    modules = _modules()
    return {mod: _imports(mod, path, modules) for mod, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or ``None`` when the graph has none."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def test_graph_sees_the_packages() -> None:
    graph = import_graph()
    assert {"world.grid", "agents.explore", "fleet.messages", "fleet.cli"} <= set(graph)
    assert "fleet.messages" in graph["fleet.transport"]
    assert "fleet.launcher" in graph["fleet.cli"]  # imported inside cmd_up: function-level imports count


def test_options_sits_at_the_bottom_of_fleet() -> None:
    assert not {d for d in import_graph()["fleet.options"] if d.split(".")[0] == "fleet"}


def test_layering() -> None:
    bad = [f"{mod} imports {dep}" for mod, deps in import_graph().items() for dep in sorted(deps)
           if LAYER[dep.split(".")[0]] > LAYER[mod.split(".")[0]]]
    assert not bad, "layering broken (world < agents < fleet):\n" + "\n".join(bad)


def test_no_import_cycles() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_find_cycle_reports_one() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_runtime_does_not_import_the_test_tooling() -> None:
    graph = import_graph()
    assert {"fleet.testing.chaos", "fleet.testing.fuzzing"} <= set(graph)
    bad = [f"{mod} imports {dep}" for mod, deps in graph.items() if not mod.startswith("fleet.testing")
           for dep in sorted(deps) if dep.startswith("fleet.testing")]
    assert not bad, "fleet.testing is test tooling, not a runtime dependency:\n" + "\n".join(bad)
