"""Execute the notebooks in notebooks/ and store their outputs in place.

    python docs/execute_notebooks.py                 # every notebook
    python docs/execute_notebooks.py notebooks/03_trajectory_tracking.ipynb

Each notebook runs as the test suite runs it (tests/test_notebooks.py): a fresh "python3"
kernel, a temporary working directory (so the files a notebook writes do not land in the
repository) and JAXQUAD_NOTEBOOK_SMALL=1 (small batches, short flights). The one difference is
matplotlib's backend: the tests use Agg, which shows nothing; here the inline backend stores
each figure as an image/png output, which GitHub and the documentation site display. The
kernel's source of jaxquad is whatever `import jaxquad` finds: set PYTHONPATH to the checkout
to refresh the outputs from a working tree that is not the installed one.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def execute(path: Path, timeout: int = 600) -> None:
    import nbclient
    import nbformat

    nb = nbformat.read(path, as_version=4)
    metadata = copy.deepcopy(nb.metadata)
    env = {"JAXQUAD_NOTEBOOK_SMALL": "1", "MPLBACKEND": "module://matplotlib_inline.backend_inline"}
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        with tempfile.TemporaryDirectory() as tmp:
            client = nbclient.NotebookClient(
                nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": tmp}}
            )
            client.execute()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    nb.metadata = metadata  # not the kernel's language_info: keep diffs to the outputs
    for cell in nb.cells:
        cell.metadata.pop("execution", None)  # timestamps: keep diffs to what changed
    nbformat.validate(nb)
    nbformat.write(nb, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: notebooks/*.ipynb")
    args = parser.parse_args(argv)
    paths = args.notebooks or sorted((ROOT / "notebooks").glob("*.ipynb"))
    for path in paths:
        print(f"executing {path}", file=sys.stderr, flush=True)
        execute(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
