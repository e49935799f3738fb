"""The notebooks run top to bottom at a small size."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# the default suite runs the paper's scenarios and a new vehicle at a small size; the others (tuning, sweeps, controllers,
# worst cases, the explorer: a minute or more each) run with -m slow
DEFAULT = {"01_paper_scenarios", "06_new_vehicle"}


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=() if p.stem in DEFAULT else pytest.mark.slow) for p in NOTEBOOKS],
    ids=[p.stem for p in NOTEBOOKS],
)
def test_notebook_runs(path, monkeypatch, tmp_path):
    monkeypatch.setenv("QUADJAX_NOTEBOOK_DURATION", "3")
    monkeypatch.setenv("QUADJAX_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    errors = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.output_type == "error"
    ]
    assert not errors


def test_a_notebook_that_raises_fails_the_test(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("raise ValueError('boom')")])
    with pytest.raises(CellExecutionError, match="boom"):
        NotebookClient(nb, timeout=120, kernel_name="python3").execute()
