"""Every example of docs/conservators.md runs, as a doctest, on a finished archive placed where the page
says (``demo/archive.zarr``)."""

import doctest
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_example_of_the_conservators_guide_runs(full_run, tmp_path, monkeypatch):
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "archive.zarr").symlink_to(full_run.archive)
    monkeypatch.chdir(tmp_path)
    result = doctest.testfile(str(ROOT / "docs" / "conservators.md"), module_relative=False, report=True,
                              optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 20 and result.failed == 0
