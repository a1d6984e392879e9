"""Execute a Jupyter notebook's code cells top to bottom, without a Jupyter kernel.

    python tests/run_notebook.py NOTEBOOK.ipynb [FIGURE_DIR]

Cells run in one namespace with the notebook's folder as working directory, as in Jupyter. A cell
whose last expression is a matplotlib Figure is "displayed" by saving it as PNG into FIGURE_DIR
(``<notebook>-cell<k>.png``), as are figures left open on pyplot. Any exception fails the run with
the cell number. Lines starting with ``%`` or ``!`` (IPython magics) are skipped. Notebooks read
``OPTCAL_NOTEBOOK_QUICK=1`` to use small settings.
"""

import ast
import json
import os
import sys
import traceback
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")


def _save(fig, out_dir, stem, tag):
    if out_dir is not None:
        fig.savefig(out_dir / f"{stem}-{tag}.png", dpi=80)


def run(notebook, out_dir=None):
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    notebook = Path(notebook).resolve()
    cells = json.loads(notebook.read_text())["cells"]
    out_dir = Path(out_dir).resolve() if out_dir else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    os.chdir(notebook.parent)
    namespace = {"__name__": "__main__"}
    code_cells = [c for c in cells if c["cell_type"] == "code"]
    for k, cell in enumerate(code_cells, 1):
        # IPython magics and shell escapes (``%matplotlib inline``, ``!ls``) have no meaning outside IPython
        source = "".join(ln for ln in cell["source"] if not ln.lstrip().startswith(("%", "!")))
        if not source.strip():
            continue
        try:
            tree = ast.parse(source, filename=f"{notebook.name}[cell {k}]")
            last = tree.body.pop() if tree.body and isinstance(tree.body[-1], ast.Expr) else None
            exec(compile(tree, f"{notebook.name}[cell {k}]", "exec"), namespace)
            value = None
            if last is not None:
                value = eval(compile(ast.Expression(last.value), f"{notebook.name}[cell {k}]", "eval"), namespace)
        except Exception:
            traceback.print_exc()
            print(f"{notebook.name}: cell {k} failed", file=sys.stderr)
            return 1
        if isinstance(value, Figure):
            _save(value, out_dir, notebook.stem, f"cell{k}")
        for j, num in enumerate(plt.get_fignums()):
            _save(plt.figure(num), out_dir, notebook.stem, f"cell{k}-{j}")
        plt.close("all")
    return 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None))
