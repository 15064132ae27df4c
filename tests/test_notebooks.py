"""Execute every notebook in notebooks/ and check what the quickstart prints.

Each notebook runs in a fresh "python3" kernel, in a temporary working directory, with
JAXQUAD_NOTEBOOK_SMALL=1 (notebooks use small batches and short flights) and the non-interactive
Agg matplotlib backend. Any cell error fails the test.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
_OPT = "--xla_backend_optimization_level"  # set by conftest.py for the suite's own compiles


def _execute(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # The kernel inherits this process's environment, less the suite's compile flag: a
    # notebook runs (and prints its timings) as a user's does.
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(_OPT)]
    monkeypatch.setenv("XLA_FLAGS", " ".join(flags))
    monkeypatch.setenv("JAXQUAD_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=600,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    return nb


def _stream_text(nb) -> str:
    return "".join(
        output.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if output.output_type == "stream" and output.get("name") == "stdout"
    )


def test_notebooks_exist():
    assert NOTEBOOK_DIR / "01_quickstart.ipynb" in NOTEBOOKS


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    nb = _execute(path, tmp_path, monkeypatch)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not [o for o in cell.outputs if o.output_type == "error"]
    if path.name == "01_quickstart.ipynb":
        _check_quickstart(_stream_text(nb))


def _check_quickstart(text: str) -> None:
    assert "batch of 16 vehicles" in text  # small mode was picked up
    # Section 1: the seed scenario climbs to about 1.09 m and hovers there.
    match = re.search(r"final altitude: ([-+0-9.eE]+) m", text)
    assert match, text
    assert abs(float(match.group(1)) - 1.0916) < 2e-3, match.group(0)
    # Section 3: every perturbed vehicle stays finite; the corrupted one is flagged.
    assert "finite vehicles: 16 of 16" in text
    assert "diverged vehicles: [0]" in text
