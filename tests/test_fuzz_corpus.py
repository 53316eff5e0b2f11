"""The regression corpus of the scan-set fuzzer (``benchmarks/fuzz_scanset.py``): each kept input ends as
recorded, a clean refusal naming the file or a correct ingest (``scanset_fuzzing.check``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import scanset_fuzzing as harness

CORPUS = Path(__file__).parent / "fuzz_corpus"
CASES = [(target.name, path.stem) for target in sorted(CORPUS.iterdir()) if target.is_dir()
         for path in sorted(target.glob("*.bin"))]


def stable(outcome: str) -> str:
    """The ending without the damaged window and the codec's words: ingest reads windows in parallel, so
    which damaged window of a file is met first depends on the threads."""
    return re.sub(r"damaged pixel data in rows .*", "damaged pixel data", outcome)


@pytest.fixture(scope="module")
def seed(tmp_path_factory):
    return harness.seed_scanset(tmp_path_factory.mktemp("fuzz") / "seed")


def test_the_corpus_covers_every_target():
    assert {target for target, _ in CASES} == set(harness.TARGETS)


@pytest.mark.parametrize("target, name", CASES)
def test_a_kept_input_ends_as_recorded(seed, target, name):
    expected = json.loads((CORPUS / target / "outcomes.json").read_text())[name]
    assert stable(harness.check(seed, target, (CORPUS / target / f"{name}.bin").read_bytes())) == stable(expected)
