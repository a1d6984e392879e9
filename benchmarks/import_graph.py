"""The import graph of optcal's own modules, module level AND function level, with its cycles.

Every ``import`` / ``from ... import`` statement anywhere in a module (inside functions, methods and
``if TYPE_CHECKING:`` blocks too) is an edge; relative imports are resolved, ``from . import x`` names
the submodule ``x`` when it is one. Prints the strongly connected components of more than one module
(the import cycles), the function-level imports of optcal modules, and module sizes in lines.

    python benchmarks/import_graph.py            # the optcal found on sys.path
    python benchmarks/import_graph.py --sizes    # also every module's size
"""

import argparse
import ast
import sys
from pathlib import Path


def module_name(package, path):
    rel = path.relative_to(package.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(package):
    """``{module: [(target, lineno, top_level), ...]}`` over every import statement of optcal's modules."""
    modules = {module_name(package, p): p for p in sorted(package.rglob("*.py"))}
    out = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        top = {id(n) for n in tree.body}
        for node in tree.body:  # `if`/`try` at module level still run at import time
            if isinstance(node, (ast.If, ast.Try)):
                top |= {id(n) for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))}
        pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = []
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    targets.append(sub if sub in modules else target)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in dict.fromkeys(targets):
                edges.append((t, node.lineno, id(node) in top))
        out[name] = edges
    return modules, out


def graph(modules, edges, *, top_level_only=False):
    g = {}
    for name, es in edges.items():
        deps = set()
        for t, _, top in es:
            if top_level_only and not top:
                continue
            # `import optcal.doe.pipeline` loads optcal.doe.pipeline (and its packages: not counted)
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name and t.startswith("optcal"):
                deps.add(t)
        g[name] = deps
    return g


def sccs(g):
    """Strongly connected components (Tarjan), each sorted; only those with more than one module."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return sorted(out, key=lambda c: (-len(c), c))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", action="store_true", help="print every module's size in lines")
    ap.add_argument("--lazy", action="store_true", help="list the function-level imports of optcal modules")
    ap.add_argument("--edges", action="store_true", help="list the edges inside each cycle")
    args = ap.parse_args()
    import optcal

    package = Path(optcal.__file__).resolve().parent
    modules, edges = imports(package)
    full, top = graph(modules, edges), graph(modules, edges, top_level_only=True)
    print(f"optcal at {package}: {len(modules)} modules, "
          f"{sum(len(p.read_text().splitlines()) for p in modules.values())} lines")
    for label, g in (("module-level imports", top), ("all imports (function-level too)", full)):
        comps = sccs(g)
        print(f"{label}: {sum(len(v) for v in g.values())} edges, {len(comps)} cycle(s)")
        for c in comps:
            print(f"  SCC of {len(c)}: {', '.join(c)}")
            if args.edges:
                for name in c:
                    for t, line, is_top in edges[name]:
                        while t and t not in modules:
                            t = t.rpartition(".")[0]
                        if t in c and t != name:
                            print(f"    {name}:{line} -> {t}{'' if is_top else '  (function level)'}")
    lazy = [(name, t, line) for name, es in edges.items() for t, line, is_top in es
            if not is_top and t.startswith("optcal")]
    print(f"function-level imports of optcal modules: {len(lazy)}")
    if args.lazy:
        for name, t, line in lazy:
            print(f"  {name}:{line} -> {t}")
    if args.sizes:
        for name, path in sorted(modules.items(), key=lambda kv: -len(kv[1].read_text().splitlines())):
            print(f"  {len(path.read_text().splitlines()):6d}  {name}")


if __name__ == "__main__":
    main()
