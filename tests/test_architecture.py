"""Facts about the package's shape: no import cycles among optcal's modules (function-level imports
included), lazy imports of optcal modules only where they keep a heavy library out, a lazy top level."""

import ast
import subprocess
import sys
from pathlib import Path

import optcal

PACKAGE = Path(optcal.__file__).resolve().parent

HEAVY = frozenset({"casadi", "scipy", "matplotlib", "pinocchio", "dask"})
"""Third-party libraries slow to import: a module may import them (or an optcal module that loads them at
import) inside a function, so that ``import optcal`` and ``optcal --help`` stay fast."""

LAZY_ALLOWED = {
    # (importing module, imported optcal module): why the import stays inside a function. Keep this short;
    # a new entry needs a reason other than "it made a cycle go away" (cycles are refused anyway).
    ("optcal.cli.*", "*"): "each command loads what it runs on first use: `optcal --help` and argument "
                           "errors stay fast",
    ("*", "optcal"): "`from .. import __version__`: the package's __init__ imports nothing at module level",
    ("*", "optcal.collision"): "callers look the self-collision check up when they call it: tests replace "
                               "optcal.collision.collision_free to plant collisions (test_cell, test_collision)",
    ("optcal._workers", "optcal.cli"): "a process-pool worker prints warnings as the CLI does; the "
                                       "simulation engine does not load the CLI in the main process",
    # Files edited in parallel (issue 15: design defaults; result convention) at the time of the split:
    # hoist these after that merge.
    ("optcal.doe.pipeline", "optcal.columns"): "hoist after the issue-15 merge",
    ("optcal.doe.pipeline", "optcal.collision"): "hoist after the issue-15 merge",
    ("optcal.doe.candidates", "optcal.columns"): "hoist after the issue-15 merge",
    ("optcal.identification", "optcal.noise"): "hoist after the issue-15 merge",
}


def _module_name(path):
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(modules):
    """Module -> [(imported name, line, at module level)] over every import statement anywhere in it.

    Relative imports are resolved; ``from . import x`` imports the submodule ``x`` when there is one; an
    ``import`` inside a top-level ``if``/``try`` runs at import time (module level).
    """
    out = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        top = {id(n) for n in tree.body}
        for node in tree.body:
            if isinstance(node, (ast.If, ast.Try)):
                top |= {id(n) for n in ast.walk(node)}
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = []
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    targets.append(sub if sub in modules else target)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            found += [(t, node.lineno, id(node) in top) for t in dict.fromkeys(targets)]
        out[name] = found
    return out


def _resolve(target, modules):
    """The optcal module ``target`` loads (``optcal.doe.pipeline.design`` -> ``optcal.doe.pipeline``), or None."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target or None


def _import_graph(module_level_only=False):
    """Module -> set of optcal modules it imports (function-level imports too, unless ``module_level_only``)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, found in _imports(modules).items():
        deps = {_resolve(t, modules) for t, _, top in found
                if t.startswith("optcal") and (top or not module_level_only)}
        graph[name] = {d for d in deps if d and d != name}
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


def _heavy_modules():
    """optcal modules whose import loads a :data:`HEAVY` library (module-level imports, transitively; importing
    ``optcal.doe.x`` runs ``optcal/doe/__init__.py`` first)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    deps = {}
    for name, found in _imports(modules).items():
        d = {t.split(".")[0] for t, _, top in found if top and t.split(".")[0] in HEAVY}
        d |= {_resolve(t, modules) for t, _, top in found if top and t.startswith("optcal")} - {None, name}
        parts = name.split(".")
        d |= {".".join(parts[:k]) for k in range(1, len(parts))}
        deps[name] = d
    heavy = set()
    for name in modules:
        seen, todo = {name}, [name]
        while todo:
            for w in deps.get(todo.pop(), ()):
                if w in HEAVY:
                    heavy.add(name)
                    todo = []
                    break
                if w not in seen:
                    seen.add(w)
                    todo.append(w)
    return heavy


def _allowed(importer, target):
    for (a, b) in LAZY_ALLOWED:
        if (a == "*" or a == importer or (a.endswith(".*") and (importer == a[:-2] or importer.startswith(a[:-1])))) and b in ("*", target):
            return True
    return False


def _lazy_imports_not_allowed():
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    heavy = _heavy_modules()
    bad = []
    for name, found in sorted(_imports(modules).items()):
        for t, line, top in found:
            target = _resolve(t, modules) if t.startswith("optcal") else None
            if top or target is None or target == name or target in heavy or _allowed(name, target):
                continue
            bad.append(f"{name}:{line} imports {target} inside a function")
    return bad


def test_no_import_cycles_function_level_imports_included():
    graph = _import_graph()
    assert "optcal.kinematics" in graph and "optcal.conventions" in graph["optcal.kinematics"]
    assert "optcal.problem" not in graph["optcal.kinematics"]  # the row table lives in optcal.conventions
    assert _cycles(graph) == []
    assert _import_graph(module_level_only=True)["optcal.columns"] < graph["optcal.columns"]  # lazy: an edge


def test_no_import_cycles_at_module_level():
    assert _cycles(_import_graph(module_level_only=True)) == []


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def test_function_level_imports_of_optcal_modules_only_keep_heavy_libraries_out():
    assert _lazy_imports_not_allowed() == []


def test_heavy_modules_are_found_through_module_level_imports():
    heavy = _heavy_modules()
    assert {"optcal.kinematics", "optcal.doe.pipeline", "optcal.doe.result"} <= heavy  # doe/__init__ loads casadi
    assert not {"optcal._files", "optcal.columns", "optcal.loading", "optcal.noise", "optcal.io"} & heavy


def test_allow_list_matches_rules():
    assert _allowed("optcal.cli.design", "optcal.doe")
    assert _allowed("optcal.report", "optcal")
    assert not _allowed("optcal.report", "optcal.columns")
    assert _allowed("optcal.cli", "optcal.columns")        # the package itself too
    assert not _allowed("optcal.client", "optcal.columns")


def test_file_plumbing_knows_no_robot():
    graph = _import_graph()
    assert graph["optcal._files"] <= {"optcal.errors", "optcal._signals"}
    assert graph["optcal.noise"] <= {"optcal.errors", "optcal._checks"}


def test_import_optcal_and_the_cli_load_no_numerics_library():
    code = ("import sys, optcal, optcal.cli; optcal.cli.build_parser(); "
            "print(sorted(m for m in ('casadi', 'scipy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
