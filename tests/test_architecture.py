"""Facts about the package's shape: no import cycles among optcal's modules, a lazy top level."""

import ast
import subprocess
import sys
from pathlib import Path

import optcal

PACKAGE = Path(optcal.__file__).resolve().parent


def _module_name(path):
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _import_graph():
    """Module -> set of optcal modules it imports at module level (imports inside functions are lazy)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        is_pkg = path.name == "__init__.py"
        package = name if is_pkg else name.rpartition(".")[0]
        deps = set()
        for node in tree.body:  # top-level statements only
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("optcal"):
                    continue
                for alias in node.names:  # `from . import _checks` imports a module
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if sub in modules else target)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("optcal")}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def _cycles(graph):
    state, stack, found = {}, [], []

    def visit(v):
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                found.append(stack[stack.index(w):] + [w])
            elif w not in state:
                visit(w)
        stack.pop()
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v)
    return found


def test_no_import_cycles():
    graph = _import_graph()
    assert "optcal.kinematics" in graph and "optcal.conventions" in graph["optcal.kinematics"]
    assert "optcal.problem" not in graph["optcal.kinematics"]  # the row table lives in optcal.conventions
    assert _cycles(graph) == []


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def test_import_optcal_and_the_cli_load_no_numerics_library():
    code = ("import sys, optcal, optcal.cli; optcal.cli.build_parser(); "
            "print(sorted(m for m in ('casadi', 'scipy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
