"""The notebooks: committed with the outputs of a full-size run, and re-executed here at the
small size (``JAXPPG_NOTEBOOK_SIZE=small``, read by their first code cell) on an in-memory
copy, so the committed files are never rewritten. Their cells assert what they show."""
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert {p.stem for p in NOTEBOOKS} >= {"alpha_convergence", "sdtree"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_with_outputs(path):
    """Every code cell was run, in order, without errors, at the full size, and the figures
    are embedded as PNG (so that they show on a code host)."""
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1))
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs)
    first = "".join(o.get("text", "") for o in code[0].outputs)
    assert first.startswith("size full"), first


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("JAXPPG_NOTEBOOK_SIZE", "small")     # the kernel inherits the environment
    nb = nbformat.read(path, as_version=4)                   # executed in memory, not written back
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    code = next(c for c in nb.cells if c.cell_type == "code")
    first = "".join(o.get("text", "") for o in code.outputs if o.output_type == "stream")
    assert first.startswith("size small"), first
