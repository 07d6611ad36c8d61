"""The project's import graph, read from the code (every import statement, also inside functions, and
``importlib.import_module("...")`` calls with a literal name): floors, imports that run up a floor, cycles.

    python scripts/import_graph.py                 # table: lines per floor, imports, upward imports, cycles
    python scripts/import_graph.py --png out.png   # also a picture of the package-level graph

Floors (imports only go down; within a floor, packages may import each other but never in a circle):
    0 core     mobilewam/
    1 domains  pipeline/, training/
    2 edges    jobs/ (the ``mobilewam`` console script is jobs/cli.py)
    3 tools    infra/, benchmarks/, examples/, scripts/ (outside the product; they may use anything)
tests/ are not part of the graph. ``tests/unit/test_import_graph.py`` fails on any upward import or cycle.
"""
from __future__ import annotations

import argparse
import ast
import os
import sys
from collections import defaultdict
from dataclasses import dataclass, field

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLOORS = {"mobilewam": 0, "pipeline": 1, "training": 1, "jobs": 2, "infra": 3, "benchmarks": 3, "examples": 3,
          "scripts": 3}
FLOOR_NAMES = {0: "core", 1: "domains", 2: "edges", 3: "tools"}


@dataclass
class Graph:
    modules: dict[str, str] = field(default_factory=dict)  # module name -> file path
    lines: dict[str, int] = field(default_factory=dict)  # module -> lines of code (non-blank)
    edges: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))  # importer -> imported
    local_imports: int = 0  # import statements inside functions
    all_imports: int = 0

    def floor(self, module: str) -> int:
        return FLOORS[module.split(".")[0]]


def _module_name(path: str, repo: str) -> str:
    rel = os.path.relpath(path, repo)[:-3].replace(os.sep, ".")
    return rel[: -len(".__init__")] if rel.endswith(".__init__") else rel


def _resolve(name: str, modules: dict[str, str]) -> str | None:
    """The project module an import names (``a.b.c`` -> the longest prefix that is a module), or None."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def _imports(tree: ast.AST, module: str, is_pkg: bool) -> list[tuple[str, bool]]:
    """(imported name, inside a function?) for every import in the file."""
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_func: bool) -> None:
        for child in ast.iter_child_nodes(node):
            f = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((a.name, f) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    pkg = module.split(".") if is_pkg else module.split(".")[:-1]
                    pkg = pkg[: len(pkg) - (child.level - 1)]
                    base = ".".join(pkg + ([base] if base else []))
                out.append((base, f))
                out.extend((f"{base}.{a.name}", f) for a in child.names)  # `from pkg import module`
            elif (isinstance(child, ast.Call) and child.args and isinstance(child.args[0], ast.Constant)
                  and isinstance(child.args[0].value, str)
                  and ((isinstance(child.func, ast.Attribute) and child.func.attr == "import_module")
                       or (isinstance(child.func, ast.Name) and child.func.id in ("import_module", "__import__")))):
                out.append((child.args[0].value, f))
            visit(child, f)

    visit(tree, False)
    return out


def build(repo: str = REPO) -> Graph:
    g = Graph()
    for top in FLOORS:
        for d, _, names in os.walk(os.path.join(repo, top)):
            if "__pycache__" in d:
                continue
            for n in names:
                if n.endswith(".py"):
                    p = os.path.join(d, n)
                    g.modules[_module_name(p, repo)] = p
    for mod, path in g.modules.items():
        src = open(path, encoding="utf-8").read()
        g.lines[mod] = sum(1 for ln in src.splitlines() if ln.strip())
        for name, in_func in _imports(ast.parse(src, path), mod, path.endswith("__init__.py")):
            target = _resolve(name, g.modules)
            if target is None:
                continue
            g.all_imports += 1
            g.local_imports += in_func
            if target != mod and not mod.startswith(target + "."):  # a module importing its own package: no edge
                g.edges[mod].add(target)
    return g


def upward(g: Graph) -> list[tuple[str, str]]:
    return sorted((a, b) for a, bs in g.edges.items() for b in bs if g.floor(b) > g.floor(a))


def cycles(g: Graph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, out, n = {}, {}, set(), [], [], [0]

    def strong(v: str) -> None:
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.edges.get(v, ()):
            if w not in index:
                strong(w)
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

    sys.setrecursionlimit(10000)
    for v in sorted(g.modules):
        if v not in index:
            strong(v)
    return out


def draw(g: Graph, out_png: str) -> str:
    """Package-level picture: one box per package (``mobilewam.model``, ``pipeline.bags`` ...) on its floor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def pkg(m: str) -> str:
        parts = m.split(".")
        return ".".join(parts[:2]) if len(parts) >= 2 and os.path.isdir(os.path.join(REPO, *parts[:2])) \
            else parts[0]

    nodes: dict[str, int] = {}
    for m in g.modules:
        p = pkg(m)
        nodes[p] = nodes.get(p, 0) + g.lines[m]
    pedges = {(pkg(a), pkg(b)) for a, bs in g.edges.items() for b in bs if pkg(a) != pkg(b)}
    by_floor: dict[int, list[str]] = defaultdict(list)
    for p in sorted(nodes):
        by_floor[FLOORS[p.split(".")[0]]].append(p)
    pos = {}
    for f, ps in by_floor.items():
        for i, p in enumerate(ps):
            pos[p] = ((i + 0.5) / len(ps), f)
    fig, ax = plt.subplots(figsize=(16, 8))
    for a, b in sorted(pedges):
        (x0, y0), (x1, y1) = pos[a], pos[b]
        up = FLOORS[b.split(".")[0]] > FLOORS[a.split(".")[0]]
        ax.annotate("", xy=(x1, y1 + 0.12), xytext=(x0, y0 - 0.12),
                    arrowprops=dict(arrowstyle="->", color="red" if up else "0.6", lw=1.6 if up else 0.6, alpha=0.7))
    for p, (x, y) in pos.items():
        ax.text(x, y, f"{p}\n{nodes[p]} lines", ha="center", va="center", fontsize=8,
                bbox=dict(boxstyle="round", fc=["#cfe8ff", "#d8f5d0", "#ffe9c7", "#eeeeee"][FLOORS[p.split('.')[0]]]))
    ax.set_yticks(range(4), [f"{FLOOR_NAMES[f]} (floor {f})" for f in range(4)])
    ax.set_ylim(-0.6, 3.6)
    ax.set_xticks([])
    n_up, n_cyc = len(upward(g)), len(cycles(g))
    ax.set_title(f"mobilewam import graph (packages; arrows = imports, red = upward): {n_up} upward imports, "
                 f"{n_cyc} cycles")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def report(g: Graph) -> str:
    rows = defaultdict(lambda: [0, 0])
    for m in g.modules:
        rows[m.split(".")[0]][0] += g.lines[m]
        rows[m.split(".")[0]][1] += 1
    lines = ["| floor | package | modules | lines |", "|---|---|---:|---:|"]
    for top in sorted(rows, key=lambda t: (FLOORS[t], t)):
        lines.append(f"| {FLOOR_NAMES[FLOORS[top]]} | {top}/ | {rows[top][1]} | {rows[top][0]} |")
    up, cyc = upward(g), cycles(g)
    lines += ["", f"imports between project modules: {g.all_imports} ({g.local_imports} inside functions)",
              f"upward imports: {len(up)}" + "".join(f"\n  {a} -> {b}" for a, b in up),
              f"cycles: {len(cyc)}" + "".join(f"\n  {' <-> '.join(c)}" for c in cyc)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--png", default=None, help="also draw the package graph here")
    args = p.parse_args(argv)
    g = build()
    print(report(g))
    if args.png:
        print(f"wrote {draw(g, args.png)}")
    return 1 if upward(g) or cycles(g) else 0


if __name__ == "__main__":
    sys.exit(main())
