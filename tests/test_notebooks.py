"""The notebooks in notebooks/: each runs top to bottom (nbclient, a fresh kernel), and each is
committed with its outputs stripped. Every ``*.ipynb`` in the folder is collected, so a new
notebook is tested without touching this file."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
#: seconds any one cell may take (JAX compiling a batched solver on a busy 2-core box included)
CELL_TIMEOUT = 240
#: seconds a whole notebook may take: a guard against a notebook that runs away (each is
#: written to run in a few minutes on 2 cores; the time is printed, not a speed claim)
NOTEBOOK_BUDGET = 600

nbformat = pytest.importorskip("nbformat")


def _ids(paths):
    return [p.name for p in paths]


def test_notebooks_found():
    assert NOTEBOOKS, "no notebooks in notebooks/"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_is_stripped(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None)
    ]
    assert not dirty, f"{path.name}: cells {dirty} have outputs or an execution count"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_runs(path):
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(path, as_version=4)
    env = dict(os.environ)
    env["MPLBACKEND"] = "Agg"  # never an interactive window
    # this checkout's jaxlns, whatever is installed
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
    )
    t0 = time.perf_counter()
    client.execute(env=env)  # raises CellExecutionError naming the cell on any error
    elapsed = time.perf_counter() - t0
    print(f"notebook-time: {path.name} {elapsed:.1f} s")
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if out.get("output_type") == "error"
    ]
    assert not errors
    assert elapsed <= NOTEBOOK_BUDGET, f"{path.name} took {elapsed:.0f} s"
