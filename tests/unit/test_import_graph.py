"""The house's floors hold: no module imports a higher floor (also inside functions, also by
``importlib.import_module("...")``), and no import cycle (``scripts/import_graph.py`` reads the graph)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import import_graph as ig  # noqa: E402


def test_no_upward_imports_and_no_cycles():
    g = ig.build()
    assert len(g.modules) > 80 and g.all_imports > 500, "the graph reader found too little: is it broken?"
    assert ig.upward(g) == [], "imports that run up a floor:\n" + "\n".join(f"{a} -> {b}" for a, b in ig.upward(g))
    assert ig.cycles(g) == [], f"import cycles: {ig.cycles(g)}"


def test_the_reader_catches_upward_local_string_imports_and_cycles(tmp_path: Path):
    """The checks can fail: a tiny tree with each kind of violation."""
    files = {
        "mobilewam/__init__.py": "",
        "mobilewam/a.py": "def f():\n    from pipeline import b  # a function-local upward import\n",
        "mobilewam/c.py": "import importlib\nM = importlib.import_module('jobs.d')\n",
        "pipeline/__init__.py": "",
        "pipeline/b.py": "from . import e\n",
        "pipeline/e.py": "from pipeline.b import x\n",
        "jobs/__init__.py": "",
        "jobs/d.py": "import mobilewam.a\n",
    }
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    g = ig.build(str(tmp_path))
    assert set(ig.upward(g)) == {("mobilewam.a", "pipeline"), ("mobilewam.a", "pipeline.b"), ("mobilewam.c", "jobs.d")}
    assert ig.cycles(g) == [["pipeline.b", "pipeline.e"]]
    assert g.local_imports == 2  # `from pipeline import b` inside f(): the package and the module
