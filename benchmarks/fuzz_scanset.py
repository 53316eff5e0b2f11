"""Coverage-guided fuzzing of the scan-set loader and ingest with atheris (run by hand).

    pip install atheris
    python benchmarks/fuzz_scanset.py --target yaml --seconds 600 --workdir /tmp/fuzz

Targets (``tests/scanset_fuzzing.py``): ``yaml``, ``responses``, ``laser``, ``spectro``, ``tiff-header``,
``tiff-body``. libFuzzer mutates the target's bytes, starting from the seed scan set's; every input goes
through ``load_scanset`` and the ingest workflow, and must end in a clean refusal or a correct ingest
(the harness's docstring). Written under ``WORKDIR/TARGET``:

- ``corpus/``: libFuzzer's corpus;
- ``bugs/``: every input that ended otherwise, with ``bugs.txt`` saying how;
- ``kinds/``: the first input of every kind of ending (refusal messages with their numbers blanked);
- ``stats.json``: inputs run, endings by kind, bugs; rewritten every ``--every`` inputs;
- ``timeout-*`` / ``crash-*``: libFuzzer's own artifacts; an input that runs over 60 s counts as a hang
  and stops the run.

``--keep DIR`` copies the bugs and one input per coarse kind of ending (the file and the message's first
words) into DIR/TARGET with ``outcomes.json`` (input -> its ending by the current code; a bug not yet fixed
stops it): the regression corpus that ``tests/test_fuzz_corpus.py`` replays.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import sys
import time
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

with atheris.instrument_imports(include=["paintscan_dask", "tifffile", "yaml"]):
    import paintscan_dask.pipeline  # noqa: F401  (instrumented before the harness imports it)
    import scanset_fuzzing as harness


def kind(outcome: str) -> str:
    """An ending with its numbers and quoted values blanked: refusals of one kind share it."""
    return re.sub(r"'[^']*'|\"[^\"]*\"|-?\d+(\.\d+)?(e-?\d+)?", "#", outcome)[:160]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", choices=list(harness.TARGETS), required=True)
    parser.add_argument("--seconds", type=int, default=600)
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--every", type=int, default=25, help="rewrite stats.json every N inputs")
    parser.add_argument("--keep", type=Path, help="copy the kinds and bugs here as a regression corpus, then stop")
    args = parser.parse_args(argv)
    out = args.workdir / args.target
    seed = args.workdir / "seed"
    if not seed.is_dir():
        harness.seed_scanset(seed)
    if args.keep:
        return keep(out, args.keep / args.target, seed)
    for sub in ("corpus", "bugs", "kinds"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (out / "corpus" / "seed").write_bytes(harness.seed_input(seed, args.target))
    stats = {"target": args.target, "inputs": 0, "bugs": 0, "kinds": {}, "started": time.time()}
    outcomes = {}

    def one(data: bytes) -> None:
        name = hashlib.sha256(data).hexdigest()[:16]
        try:
            outcome = harness.check(seed, args.target, data)
        except harness.Bug as exc:
            outcome = f"BUG {exc}"
            stats["bugs"] += 1
            (out / "bugs" / f"{name}.bin").write_bytes(data)
            with open(out / "bugs" / "bugs.txt", "a") as log:
                log.write(f"{name} {exc}\n")
        k = kind(outcome)
        if k not in stats["kinds"]:
            (out / "kinds" / f"{name}.bin").write_bytes(data)
            outcomes[name] = outcome
            (out / "kinds" / "outcomes.json").write_text(json.dumps(outcomes, indent=1))
        stats["kinds"][k] = stats["kinds"].get(k, 0) + 1
        stats["inputs"] += 1
        if stats["inputs"] % args.every == 0:
            stats["seconds"] = time.time() - stats["started"]
            (out / "stats.json").write_text(json.dumps(stats, indent=1))

    atheris.Setup([sys.argv[0], str(out / "corpus"), f"-max_total_time={args.seconds}", "-rss_limit_mb=4096", "-timeout=60",
                   f"-artifact_prefix={out}/",  # libFuzzer's slow-unit-* and crash-* files go there
                   f"-max_len={max(4096, 2 * len(harness.seed_input(seed, args.target)))}"], one)
    atheris.Fuzz()


def keep(out: Path, corpus: Path, seed: Path) -> None:
    """Copy into ``corpus`` every bug input and one input per coarse kind of ending (the file and the first
    words of the message), each with its ending by the current code."""
    corpus.mkdir(parents=True, exist_ok=True)
    target = out.name
    outcomes, coarse = {}, set()
    for path in sorted([*(out / "bugs").glob("*.bin"), *(out / "kinds").glob("*.bin")]):
        outcome = harness.check(seed, target, path.read_bytes())  # a bug left unfixed stops here
        key = " ".join(kind(outcome).split()[:4])
        if path.parent.name == "kinds" and key in coarse:
            continue
        coarse.add(key)
        outcomes[path.stem] = outcome
        shutil.copy(path, corpus / path.name)
    (corpus / "outcomes.json").write_text(json.dumps(outcomes, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
