"""The package's shape: small modules, no import cycles (function-local imports included), no thread-count changes.

Everything here reads the source with :mod:`ast`; nothing of ``torchrl_devdagger`` is imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "torchrl_devdagger"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE
MAX_LINES = 600


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(path): path for path in sorted(ROOT.rglob("*.py"))}


MODULES = _modules()


def _trees() -> dict[str, ast.Module]:
    return {name: ast.parse(path.read_text(encoding="utf-8"), filename=str(path)) for name, path in MODULES.items()}


def _package_of(name: str) -> str:
    """The package a module's relative imports start from (a package is its own)."""
    return name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]


def _resolve(module: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = _package_of(module).split(".")
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _nearest_module(name: str) -> str | None:
    """``name`` or its longest prefix that is a module of the package (``pkg.mod.func`` -> ``pkg.mod``)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str, tree: ast.Module) -> set[str]:
    """The package's modules that ``module`` imports anywhere in its file (module level or in a function)."""
    targets: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(module, node)
            # ``from pkg import name``: the module ``pkg.name`` where there is one, else ``pkg`` itself
            names = [f"{source}.{alias.name}" if f"{source}.{alias.name}" in MODULES else source for alias in node.names]
        else:
            continue
        for name in names:
            if name == PACKAGE or name.startswith(PACKAGE + "."):
                target = _nearest_module(name)
                if target is not None and target != module:
                    targets.add(target)
    return targets


def strongly_connected_components(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm (iterative, so a deep chain of imports cannot exhaust the recursion limit)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, successors = work[-1]
            advanced = False
            for succ in successors:
                if succ not in index:
                    index[succ] = low[succ] = counter
                    counter += 1
                    stack.append(succ)
                    on_stack.add(succ)
                    work.append((succ, iter(sorted(graph.get(succ, ())))))
                    advanced = True
                    break
                if succ in on_stack:
                    low[node] = min(low[node], index[succ])
            if advanced:
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                components.append(sorted(component))
    return components


def _cycle_in(component: list[str], graph: dict[str, set[str]]) -> list[str]:
    """One import cycle through the component's first module, for the failure message."""
    members, start = set(component), component[0]
    paths, seen = [[start]], {start}
    while paths:
        path = paths.pop(0)
        for succ in sorted(graph[path[-1]] & members):
            if succ == start:
                return [*path, start]
            if succ not in seen:
                seen.add(succ)
                paths.append([*path, succ])
    return component


# ------------------------------------------------------------------ the checker checks itself
def test_tarjan_finds_the_cycles_of_a_known_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": {"e"}, "e": {"d"}, "f": {"a"}, "g": set()}
    components = sorted(c for c in strongly_connected_components(graph) if len(c) > 1)
    assert components == [["a", "b", "c"], ["d", "e"]]
    assert _cycle_in(["a", "b", "c"], graph) == ["a", "b", "c", "a"]
    assert all(len(c) == 1 for c in strongly_connected_components({"x": {"y"}, "y": set()}))


def test_imports_are_resolved_relative_and_absolute_and_function_local():
    module = f"{PACKAGE}.dagger.trainer"
    assert module in MODULES, "the checker's example module moved: pick another"
    source = f"""
import {PACKAGE}.modules.gp.policy
from . import gates
from .. import factories
from ..modules import gp
from .learners import GPLearner
from {PACKAGE}.config import RecipeConfig
import torch

def later():
    from ..envs.cartpole import make_cartpole_env
"""
    found = imports_of(module, ast.parse(source))
    assert found == {
        f"{PACKAGE}.modules.gp.policy", f"{PACKAGE}.dagger.gates", f"{PACKAGE}.factories", f"{PACKAGE}.modules.gp",
        f"{PACKAGE}.dagger.learners", f"{PACKAGE}.config", f"{PACKAGE}.envs.cartpole",
    }
    package = f"{PACKAGE}.dagger"
    assert imports_of(package, ast.parse("from .gates import make_gate\nfrom . import trainer")) == {
        f"{PACKAGE}.dagger.gates", f"{PACKAGE}.dagger.trainer"}


# ------------------------------------------------------------------ the package
def test_no_module_is_over_600_lines():
    lengths = {name: len(path.read_text(encoding="utf-8").splitlines()) for name, path in MODULES.items()}
    assert len(lengths) > 10, f"found only {sorted(lengths)} under {ROOT}"
    too_long = {name: n for name, n in sorted(lengths.items()) if n > MAX_LINES}
    assert not too_long, f"modules over {MAX_LINES} lines (split them): " + ", ".join(
        f"{MODULES[name].relative_to(ROOT.parent)} ({n} lines)" for name, n in too_long.items())


def test_no_import_cycle_among_the_package_modules():
    graph = {name: imports_of(name, tree) for name, tree in _trees().items()}
    assert sum(len(targets) for targets in graph.values()) > len(graph), "the import graph looks empty: is the parser right?"
    cycles = [c for c in strongly_connected_components(graph) if len(c) > 1]
    assert not cycles, "import cycles (function-local imports count):\n" + "\n".join(
        f"  {len(c)} modules {c}; e.g. {' -> '.join(_cycle_in(c, graph))}" for c in cycles)


def _set_num_threads_calls(tree: ast.Module) -> list[int]:
    """The lines calling ``torch.set_num_threads`` (or ``set_num_interop_threads``), however it was imported."""
    names = {"set_num_threads", "set_num_interop_threads"}
    aliases = {alias.asname or alias.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module == "torch"
               for alias in node.names if alias.name in names}
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            if (isinstance(func, ast.Attribute) and func.attr in names) or (isinstance(func, ast.Name) and func.id in aliases):
                lines.append(node.lineno)
    return sorted(lines)


def test_no_library_module_changes_torch_threads():
    assert _set_num_threads_calls(ast.parse("import torch\ntorch.set_num_threads(1)\nfrom torch import set_num_threads as s\n"
                                            "s(2)\nthreads.set_num_threads(3)")) == [2, 4, 5]
    offenders = {name: lines for name, tree in _trees().items() if (lines := _set_num_threads_calls(tree))}
    assert not offenders, "library modules calling torch.set_num_threads (a script's choice, not the library's): " + ", ".join(
        f"{MODULES[name].relative_to(ROOT.parent)}:{','.join(map(str, lines))}" for name, lines in offenders.items())
