"""Every notebook in notebooks/ runs top to bottom (small settings) and draws its figures.

Each notebook runs in its own process through ``tests/run_notebook.py`` with
``OPTCAL_NOTEBOOK_QUICK=1``; figures the notebook displays are saved as PNG into a temporary folder.
"""

import ast
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import optcal

pytestmark = pytest.mark.notebooks  # `-m "not notebooks"` skips them in a quick development loop; CI runs them

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
RUNNER = ROOT / "tests" / "run_notebook.py"
PNG = b"\x89PNG\r\n\x1a\n"


def _displayed_figures(nb):
    """Code cells (1-based among code cells) whose last line is a plot_* call: they display a figure."""
    cells = [c for c in json.loads(nb.read_text())["cells"] if c["cell_type"] == "code"]
    out = []
    for k, cell in enumerate(cells, 1):
        lines = [ln for ln in "".join(cell["source"]).splitlines() if ln.strip()]
        if lines and lines[-1].lstrip().startswith("plot_"):
            out.append(k)
    return out


def test_there_are_six_notebooks_without_outputs():
    assert [nb.name for nb in NOTEBOOKS] == ["01_set_size.ipynb", "02_o1_vs_o3.ipynb", "03_design_4dof.ipynb",
                                            "04_calibration_study.ipynb", "05_your_own_robot.ipynb",
                                            "06_industrial_arm.ipynb"]
    for nb in NOTEBOOKS:
        data = json.loads(nb.read_text())
        assert data["nbformat"] == 4
        for cell in data["cells"]:
            if cell["cell_type"] == "code":
                assert cell["outputs"] == [] and cell["execution_count"] is None, nb.name


def test_notebooks_match_their_generator():
    r = subprocess.run([sys.executable, str(ROOT / "notebooks" / "make_notebooks.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


PUBLIC_MODULES = ("optcal", "optcal.plots")  # what a notebook may import from


def _optcal_names(source):
    """(module, name) pairs a code source takes from optcal: imports, and attributes of the ``oc`` alias."""
    tree = ast.parse(source)
    aliases, used = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "optcal":
                    used.append((a.name, None))
                    aliases.add(a.asname or a.name)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "optcal":
            used += [(node.module, a.name) for a in node.names]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            used.append(("optcal", node.attr))
    return used


def test_notebooks_use_the_public_api_only():
    for nb in NOTEBOOKS:
        cells = [c for c in json.loads(nb.read_text())["cells"] if c["cell_type"] == "code"]
        source = "\n".join(ln for c in cells for ln in "".join(c["source"]).splitlines() if not ln.lstrip().startswith("%"))
        used = _optcal_names(source)
        assert used, nb.name
        for module, name in used:
            assert module in PUBLIC_MODULES, f"{nb.name} imports from {module}"
            if name is not None:
                assert name in importlib.import_module(module).__all__, f"{nb.name}: {module}.{name} is not public"


def test_public_api_check_can_fail():
    used = _optcal_names("import optcal as oc\nfrom optcal.doe._pool import beats\noc._compile\noc.design(p)")
    assert ("optcal.doe._pool", "beats") in used and ("optcal", "_compile") in used and ("optcal", "design") in used
    assert "_compile" not in optcal.__all__ and "design" in optcal.__all__


@pytest.mark.parametrize("nb", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_and_draws(nb, tmp_path):
    env = dict(os.environ, OPTCAL_NOTEBOOK_QUICK="1", MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(RUNNER), str(nb), str(tmp_path)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, f"{nb.name} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    expected = _displayed_figures(nb)
    assert expected, f"{nb.name} displays no figure"
    produced = sorted(tmp_path.glob("*.png"))
    assert {f"{nb.stem}-cell{k}.png" for k in expected} <= {p.name for p in produced}
    for p in produced:
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 5000, p.name


def _tiny_notebook(path, sources):
    cells = [{"cell_type": "code", "execution_count": None, "metadata": {}, "outputs": [],
              "source": src.splitlines(keepends=True)} for src in sources]
    path.write_text(json.dumps({"cells": cells, "metadata": {}, "nbformat": 4, "nbformat_minor": 5}))


def test_runner_saves_displayed_figures_skips_magics_and_fails_on_errors(tmp_path):
    good = tmp_path / "good.ipynb"
    _tiny_notebook(good, ["%matplotlib inline\nfrom optcal.plots import plot_pareto\nx = 1",
                          "plot_pareto([{'O1': 0.9, 'O3': 1.0}])", "y = x + 1"])
    r = subprocess.run([sys.executable, str(RUNNER), str(good), str(tmp_path / "fig")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert [p.name for p in (tmp_path / "fig").iterdir()] == ["good-cell2.png"]
    bad = tmp_path / "bad.ipynb"
    _tiny_notebook(bad, ["x = 1", "raise ValueError('boom')", "open('never', 'w')"])
    r = subprocess.run([sys.executable, str(RUNNER), str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "cell 2 failed" in r.stderr and "boom" in r.stderr
    assert not (tmp_path / "never").exists()
