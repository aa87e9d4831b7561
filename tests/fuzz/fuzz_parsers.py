"""Coverage-guided fuzz target (atheris) for the pairs-file and intrinsics parsers.

    python tests/fuzz/fuzz_parsers.py -max_total_time=30

Any exception other than InputError is a bug: users must get one-line errors.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import atheris

with atheris.instrument_imports():
    from dvmcli.errors import InputError
    from dvmcli.io.intrinsics import parse_K
    from dvmcli.io.pairs import parse_box, parse_pair, parse_rotation, read_pairs

BASE = Path(tempfile.mkdtemp(prefix="dvm-fuzz-"))
PAIRS = BASE / "pairs.jsonl"


def _expect_input_error(fn, *args) -> None:
    try:
        fn(*args)
    except InputError:
        pass


def test_one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    text = fdp.ConsumeUnicodeNoSurrogates(300)
    _expect_input_error(parse_K, text, BASE)
    _expect_input_error(parse_box, text)
    PAIRS.write_text(text, encoding="utf-8")
    _expect_input_error(lambda: list(read_pairs(PAIRS)))
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return
    _expect_input_error(parse_pair, obj, BASE, 1)
    _expect_input_error(parse_K, obj, BASE)
    _expect_input_error(parse_box, obj)
    _expect_input_error(parse_rotation, obj, BASE)


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
