"""Every notebook in notebooks/ runs from top to bottom without raising (nbclient).

The kernel is the interpreter running the tests (a temporary ``python3`` kernelspec
pointing at ``sys.executable`` is put first on ``JUPYTER_PATH``), and
``NMP_JAX_NOTEBOOK_SMALL=1`` shrinks horizons, run counts and tuning steps. The stored
notebooks carry no outputs; their structure (title and one paragraph first, float64
on) is checked without a kernel.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = [
    "01_reproduce_cdc2002.ipynb",
    "02_monte_carlo_robustness.ipynb",
    "03_gradient_tuning.ipynb",
    "04_bring_your_own_plant.ipynb",
]
CELL_TIMEOUT_S = 900


@pytest.fixture
def small_kernel(tmp_path, monkeypatch):
    """A ``python3`` kernel running this interpreter, with the small sizes switched on."""
    spec_dir = tmp_path / "jupyter" / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (nmp_jax tests)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("NMP_JAX_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    work = tmp_path / "work"
    work.mkdir()
    return work


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name, small_kernel):
    path = NOTEBOOK_DIR / name
    assert path.exists(), f"missing notebook {path}"
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(small_kernel)}},
    )
    client.execute()  # raises CellExecutionError naming the cell if one fails
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_structure(name):
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    nbformat.validate(nb)
    first = nb.cells[0]
    assert first.cell_type == "markdown"
    lines = first.source.strip().splitlines()
    assert lines[0].startswith("# "), "a notebook opens with a title"
    assert len([p for p in first.source.split("\n\n")[1:] if p.strip()]) == 1, "then one paragraph"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert 'jax.config.update("jax_enable_x64", True)' in code[0].source
    assert "NMP_JAX_NOTEBOOK_SMALL" in code[0].source
    # stored without outputs, to keep the repository small
    for c in code:
        assert not c.get("outputs") and c.get("execution_count") is None
    assert nb.metadata["kernelspec"]["name"] == "python3"
