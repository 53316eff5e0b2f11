"""The regression corpus of the scan-set fuzzer (``benchmarks/fuzz_scanset.py``): each kept input ends as
recorded, a clean refusal naming the file or a correct ingest (``scanset_fuzzing.check``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import scanset_fuzzing as harness

CORPUS = Path(__file__).parent / "fuzz_corpus"
CASES = [(target.name, path.stem) for target in sorted(CORPUS.iterdir()) if target.is_dir()
         for path in sorted(target.glob("*.bin"))]


@pytest.fixture(scope="module")
def seed(tmp_path_factory):
    return harness.seed_scanset(tmp_path_factory.mktemp("fuzz") / "seed")


def test_the_corpus_covers_every_target():
    assert {target for target, _ in CASES} == set(harness.TARGETS)


@pytest.mark.parametrize("target, name", CASES)
def test_a_kept_input_ends_as_recorded(seed, target, name):
    expected = json.loads((CORPUS / target / "outcomes.json").read_text())[name]
    assert harness.check(seed, target, (CORPUS / target / f"{name}.bin").read_bytes()) == expected
