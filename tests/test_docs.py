"""The documentation stays true to the repository: the API reference is current, links resolve, and the
files that docstrings and pages name exist."""

from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
NAMED_FILE = re.compile(r"(?<![\w/.-])((?:docs|benchmarks|tests)/[\w./-]*?\.(?:md|py))(?![\w])")
"""A repository file named in prose: ``docs/....md``, ``benchmarks/....py`` or ``tests/....py``."""


def _api_module():
    spec = importlib.util.spec_from_file_location("docs_api", ROOT / "docs" / "api.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_api_reference_is_what_docs_api_py_generates_now():
    expected = _api_module().generate()
    actual = (ROOT / "docs" / "api.md").read_text() if (ROOT / "docs" / "api.md").is_file() else ""
    assert actual == expected, "docs/api.md is stale: run `python docs/api.py` and commit docs/api.md"


def _relative_links(page: Path) -> list[str]:
    links = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL (http:, mailto:, ...) or an anchor within the page
        links.append(target.split("#", 1)[0])
    return links


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_of_a_page_resolves_to_a_file_in_the_repository(page):
    broken = []
    for target in _relative_links(page):
        resolved = (page.parent / target).resolve()
        if not resolved.exists() or ROOT not in (resolved, *resolved.parents):
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)}: links to missing files: {broken}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_file_a_page_names_exists(page):
    missing = sorted({path for path in NAMED_FILE.findall(page.read_text()) if not (ROOT / path).is_file()})
    assert not missing, f"{page.relative_to(ROOT)} names files that do not exist: {missing}"


def _docstrings(source: str):
    """Every string that stands alone as a statement: module, class, function and attribute docstrings."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            yield node.lineno, node.value.value


def test_every_file_a_docstring_of_the_package_names_exists():
    missing = []
    for path in sorted((ROOT / "paintscan_dask").rglob("*.py")):
        for line, text in _docstrings(path.read_text()):
            missing += [f"{path.relative_to(ROOT)}:{line}: {name}" for name in NAMED_FILE.findall(text)
                        if not (ROOT / name).is_file()]
    assert not missing, "docstrings name files that do not exist:\n" + "\n".join(missing)


def test_the_file_patterns_find_what_they_should():
    assert NAMED_FILE.findall("see docs/method.md, `benchmarks/height_tiling.py` and tests/test_x.py.") == [
        "docs/method.md", "benchmarks/height_tiling.py", "tests/test_x.py"]
    assert NAMED_FILE.findall("paintscan_dask/docs/x.md or mydocs/x.md") == []
    assert LINK.findall("[a](docs/x.md#part) and ![b](<img.png>) and [c](https://x.org)") == [
        "docs/x.md#part", "img.png", "https://x.org"]
