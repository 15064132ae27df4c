"""The documentation: its Python snippets run, the site builds, the notebooks carry outputs.

- Every ```python block of README.md and docs/*.md runs, the blocks of a page in order in one
  namespace, in a temporary working directory, as a user would run them (float32, JAX's
  default; the suite's float64 is restored afterwards). Shell and TOML blocks are not run.
- `mkdocs build --strict` (mkdocs.yml) passes: no warning, no broken link, every page in the
  navigation.
- The API reference covers every public name of `jaxquad` and every namespace it documents.
- Every notebook in notebooks/ is committed with its outputs (refreshed by
  docs/execute_notebooks.py): each code cell executed, in order, and a figure where it plots.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import jax
import pytest

import jaxquad

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
NAMESPACES = [
    "control",
    "trajectory",
    "flatness",
    "sysid",
    "sweep",
    "tuning",
    "ground",
    "motor",
    "sizing",
    "io",
    "plots",
    "sensors",
    "wind",
]

_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def python_blocks(page: Path) -> list[str]:
    return _FENCE.findall(page.read_text(encoding="utf-8"))


def _page_id(page: Path) -> str:
    return str(page.relative_to(ROOT))


SNIPPET_PAGES = [page for page in PAGES if python_blocks(page)]


def test_pages_with_snippets_are_found():
    names = {page.name for page in SNIPPET_PAGES}
    assert {"README.md", "python-api.md", "sweeps.md"} <= names


@pytest.mark.parametrize("page", SNIPPET_PAGES, ids=_page_id)
def test_python_snippets_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    x64 = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    namespace: dict = {"__name__": f"docs_snippet_{page.stem.replace('-', '_')}"}
    try:
        for i, block in enumerate(python_blocks(page)):
            code = compile(block, f"{page.name} (python block {i + 1})", "exec")
            exec(code, namespace)  # noqa: S102 (the documentation's own code)
    finally:
        jax.config.update("jax_enable_x64", x64)


def test_public_names_are_in_the_api_reference():
    api = ROOT / "docs" / "api"
    directives = set()
    for page in api.glob("*.md"):
        directives |= set(re.findall(r"^::: (jaxquad[\w.]*)\s*$", page.read_text(), re.M))
    overview = (api / "index.md").read_text()
    missing = []
    for name in jaxquad.__all__:
        if isinstance(getattr(jaxquad, name), types.ModuleType):
            continue
        if f"jaxquad.{name}" not in directives and f"`{name}`" not in overview:
            missing.append(name)
    assert not missing, f"public names missing from docs/api/: {missing}"
    for namespace in NAMESPACES:
        assert f"jaxquad.{namespace}" in directives, namespace
    private = [d for d in directives if re.search(r"\._|\.cli", d)]
    assert not private, f"the API reference names private modules: {private}"


_SITE_PLUGINS = ("mkdocs", "material", "mkdocstrings_handlers.python", "mkdocs_jupyter")
_MISSING = [name for name in _SITE_PLUGINS if importlib.util.find_spec(name) is None]


@pytest.fixture(scope="module")
def site_build(tmp_path_factory):
    """`mkdocs build --strict` in a subprocess, started once for the module; its log file."""
    if _MISSING:
        yield None
        return
    out = tmp_path_factory.mktemp("site")
    log = out / "build.log"
    with open(log, "w") as sink:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out / "site")],
            cwd=ROOT,
            stdout=sink,
            stderr=subprocess.STDOUT,
            env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        )
    try:
        yield proc, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module", autouse=True)
def _build_the_site_alongside(request):
    """Start the site's build before the snippets run: it mostly needs the core that JAX's
    compiler leaves idle, so the build adds little to the suite's wall time."""
    if any(item.name == "test_mkdocs_build_strict" for item in request.session.items):
        request.getfixturevalue("site_build")


def test_mkdocs_build_strict(site_build):
    if site_build is None:
        pytest.skip(f"{', '.join(_MISSING)} not installed (pip install -e '.[docs]')")
    proc, out = site_build
    returncode = proc.wait(timeout=300)
    log = (out / "build.log").read_text()
    assert returncode == 0, log
    assert "WARNING" not in log, log
    assert (out / "site" / "api" / "jaxquad" / "index.html").exists()
    assert (out / "site" / "notebooks" / "01_quickstart" / "index.html").exists()


def _plots(source: str) -> bool:
    return bool(re.search(r"plt\.show\(|display\(Image", source))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_committed_with_outputs(path):
    """A notebook is committed executed (python docs/execute_notebooks.py): every code cell
    ran, in order, from a fresh kernel, without an error, and the figures are stored."""
    nb = json.loads(path.read_text(encoding="utf-8"))
    if importlib.util.find_spec("nbformat") is not None:
        import nbformat

        nbformat.validate(nbformat.reads(path.read_text(encoding="utf-8"), as_version=4))
    assert nb["metadata"]["kernelspec"]["name"] == "python3"
    code = [cell for cell in nb["cells"] if cell["cell_type"] == "code"]
    assert code
    counts = [cell.get("execution_count") for cell in code]
    assert counts == list(range(1, len(code) + 1)), (
        f"{path.name}: execution counts {counts}; refresh with python docs/execute_notebooks.py"
    )
    images = 0
    for cell in code:
        outputs = cell.get("outputs", [])
        assert not [o for o in outputs if o["output_type"] == "error"], path.name
        cell_images = sum("image/png" in o.get("data", {}) for o in outputs)
        if _plots("".join(cell["source"])):
            assert cell_images, f"{path.name}: a cell that plots has no stored figure"
        images += cell_images
    assert any(cell.get("outputs") for cell in code), f"{path.name}: no outputs"
    if any(_plots("".join(cell["source"])) for cell in code):
        assert images
