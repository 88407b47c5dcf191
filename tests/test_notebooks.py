"""Execute every notebook in notebooks/ (small sizes: ACPD_NB_SMALL=1) and fail on any cell error.

Slow (a kernel start plus JAX compilations per notebook): ``python -m pytest -q -m slow
tests/test_notebooks.py``.  Skips cleanly when nbclient, nbformat or ipykernel are missing
(they are in the ``test`` extra).  The notebooks run on a copy: the committed outputs are left
alone.
"""

import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
CellExecutionError = pytest.importorskip("nbclient.exceptions").CellExecutionError

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_notebooks_found():
    assert len(NOTEBOOKS) >= 6, NOTEBOOKS


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("ACPD_NB_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(path, as_version=4)
    # the kernel must be this interpreter (jupyter_client maps the "python3" kernel's
    # "python" command to sys.executable); checked in the kernel itself before anything else
    check = nbformat.v4.new_code_cell(
        f"import sys\nassert sys.prefix == {sys.prefix!r}, sys.prefix")
    nb.cells.insert(0, check)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.execute()
    except CellExecutionError as e:  # the cell's traceback, shortened
        pytest.fail(f"{path.name}: a cell raised\n{str(e)[-3000:]}", pytrace=False)
