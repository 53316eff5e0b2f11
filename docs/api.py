"""Write docs/api.md, the API reference of paintscan_dask, from its docstrings.

    python docs/api.py

Every public module of the package (found by walking it with pkgutil; a module or package whose name
starts with "_" is skipped, and so is everything inside it) gets the first paragraph of its docstring,
then every public function and class defined in it (not imported into it), in alphabetical order, with
its signature and the first paragraph of its docstring. ``tests/test_docs.py`` checks that docs/api.md
is what this script writes now.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "paintscan_dask"
OUTPUT = ROOT / "docs" / "api.md"

HEADER = """# API reference

Generated from the docstrings by `python docs/api.py`; do not edit by hand. For each public module of
`paintscan_dask`: the first paragraph of its docstring, then its public functions and classes with their
signatures. The method behind them: `docs/method.md`; the conventions: `docs/conventions.md`.
"""


def first_paragraph(obj) -> str:
    """The first paragraph of an object's docstring, on one line ("" without a docstring)."""
    doc = inspect.getdoc(obj) if obj is not None else None
    if not doc:
        return ""
    paragraph = re.split(r"\n\s*\n", doc.strip(), maxsplit=1)[0]
    return " ".join(line.strip() for line in paragraph.splitlines())


def signature(obj) -> str:
    """``(a, b=1, *, c=None)``, with memory addresses of default values blanked so that the text is stable."""
    try:
        text = str(inspect.signature(obj))
    except (TypeError, ValueError):
        return "(...)"
    return re.sub(r" at 0x[0-9a-fA-F]+", "", text)


def public_modules(package_name: str = PACKAGE) -> list[str]:
    """Names of the package and of every module under it whose dotted path has no part starting with "_"."""
    package = importlib.import_module(package_name)
    names = [package_name]
    for info in pkgutil.walk_packages(package.__path__, prefix=package_name + ".", onerror=lambda name: None):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return sorted(set(names))


def members(module) -> list[tuple[str, object]]:
    """Public functions and classes defined in ``module`` itself, by name."""
    out = []
    for name, obj in vars(module).items():
        if name.startswith("_") or not (inspect.isfunction(obj) or inspect.isclass(obj)):
            continue
        if getattr(obj, "__module__", None) == module.__name__:
            out.append((name, obj))
    return sorted(out, key=lambda item: item[0])


def module_section(name: str) -> str:
    """The markdown of one module."""
    lines = [f"## `{name}`", ""]
    try:
        module = importlib.import_module(name)
    except Exception as error:  # a module that does not import is listed as such, not skipped silently
        return "\n".join(lines + [f"Could not be imported: {type(error).__name__}.", ""])
    summary = first_paragraph(module)
    if summary:
        lines += [summary, ""]
    for member_name, obj in members(module):
        kind = "class" if inspect.isclass(obj) else "def"
        text = first_paragraph(obj)
        lines.append(f"- `{kind} {member_name}{signature(obj)}`" + (f": {text}" if text else ""))
    if lines[-1] != "":
        lines.append("")
    return "\n".join(lines)


def generate() -> str:
    """The whole text of docs/api.md."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    import numpy as np

    # default values that are arrays print the same whatever print options a caller (or a test) has set
    with np.printoptions(precision=8, threshold=1000, edgeitems=3, linewidth=75, suppress=False, sign="-",
                         floatmode="maxprec", legacy=False):
        sections = [module_section(name) for name in public_modules()]
    return HEADER + "\n" + "\n".join(sections)


def main() -> None:
    OUTPUT.write_text(generate())
    print(f"wrote {OUTPUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
