"""The notebooks run end to end at a tiny size."""

import os

import nbformat
import pytest
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))
NOTEBOOKS = sorted(f for f in os.listdir(os.path.join(HERE, "..", "notebooks"))
                   if f.endswith(".ipynb"))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name, monkeypatch, tmp_path):
    monkeypatch.setenv("JSHEAR_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("JSHEAR_NOTEBOOK_OUT", str(tmp_path))
    path = os.path.join(HERE, "..", "notebooks", name)
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": os.path.dirname(path)}}).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any(o.get("output_type") == "display_data" for o in outputs)  # figures were drawn
