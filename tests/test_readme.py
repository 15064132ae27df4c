"""The README's Quickstart is what CI runs, and the documented commands exist."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _quickstart_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```sh\n(.*?)\n```", section, flags=re.S)


def test_quickstart_has_exactly_two_commands_and_ci_runs_the_second():
    commands = _quickstart_commands()
    assert len(commands) == 2
    assert "jaxquad sweep" in commands[0] and "--out" in commands[0]
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == commands[1]
    assert "pytest" in commands[1]


def test_readme_is_a_front_door_and_its_links_resolve():
    """The README stays short (the manual is docs/), and every relative link of the README
    and the docs pages names a file or folder of the repository."""
    readme = ROOT / "README.md"
    assert len(readme.read_text().splitlines()) <= 200
    docs = ROOT / "docs"
    pages = [readme, *sorted(docs.glob("*.md")), *sorted(docs.glob("api/*.md"))]
    assert len(pages) > 5
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name}: broken link {target}"


def _nav_files(entries):
    for entry in entries:
        if isinstance(entry, str):
            yield entry
        elif isinstance(entry, dict):
            for value in entry.values():
                yield from _nav_files(value if isinstance(value, list) else [value])


def test_site_navigation_names_every_page():
    """mkdocs.yml's navigation lists every page of docs/ and every notebook, and nothing else."""
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = list(_nav_files(config["nav"]))
    docs = ROOT / config.get("docs_dir", "docs")
    for target in nav:
        assert (docs / target).is_file(), f"mkdocs.yml: nav names a missing page {target}"
    pages = {str(p.relative_to(docs)) for p in docs.rglob("*.md")}
    pages |= {f"notebooks/{p.name}" for p in (ROOT / "notebooks").glob("*.ipynb")}
    assert pages == set(nav), f"pages not in the nav: {sorted(pages - set(nav))}"
