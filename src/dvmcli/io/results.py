"""Result JSON: the shipped JSON Schema, validation, durable JSONL writing, reading."""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from functools import cache
from importlib import resources
from pathlib import Path
from typing import IO, Any

from dvmcli.errors import InputError

__all__ = [
    "append_jsonl",
    "atomic_write_bytes",
    "atomic_write_text",
    "dumps",
    "load_results",
    "pretty",
    "result_schema",
    "validate_result",
]


@cache
def result_schema() -> dict:
    """The JSON Schema (draft 2020-12) of one result line, shipped in the package."""
    text = resources.files("dvmcli.io").joinpath("schema/result.schema.json").read_text("utf-8")
    return json.loads(text)


def _check_finite(obj: Any, where: str = "$") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"non-finite number at {where}")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def validate_result(obj: dict) -> None:
    """Raise ``ValueError`` unless ``obj`` is a contract-valid result or failure record.

    Uses ``jsonschema`` when installed (a test extra); always checks the
    required keys and that no number is NaN or infinite.
    """
    _check_finite(obj)
    try:
        import jsonschema
    except ImportError:  # pragma: no cover - the test extra installs it
        required = result_schema()["$defs"]["failure" if obj.get("error") else "result"]["required"]
        missing = [k for k in required if k not in obj]
        if missing:
            raise ValueError(f"result lacks keys {missing}") from None
        return
    error = jsonschema.exceptions.best_match(_validator().iter_errors(obj))
    if error is not None:
        raise ValueError(f"result does not match the schema: {error.message}")


@cache
def _validator():
    """The schema's validator, built once: ``jsonschema.validate`` checks the schema itself and
    builds a validator on every call (about 0.1 s a result, a tenth of a batch's time a pair)."""
    import jsonschema

    schema = result_schema()
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def dumps(obj: Any) -> str:
    """Compact, deterministic JSON (key order as built, no NaN allowed)."""
    return json.dumps(obj, allow_nan=False, separators=(", ", ": "))


def pretty(obj: Any) -> str:
    """Indented JSON with every list of numbers kept on one line (readable matrices)."""
    text = json.dumps(obj, indent=2, allow_nan=False)
    # Collapse innermost arrays (no nested brackets or objects inside).
    return re.sub(
        r"\[\s*([^\[\]{}]*?)\s*\]", lambda m: "[" + re.sub(r"\s*\n\s*", " ", m.group(1)) + "]", text
    )


def append_jsonl(fh: IO[str], obj: dict) -> None:
    """Write one complete line and push it to disk, so a killed run keeps it."""
    fh.write(dumps(obj) + "\n")
    fh.flush()
    os.fsync(fh.fileno())


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename (never a torn file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes 0600 files; give the result the usual umask-based mode.
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def load_results(path: str | Path) -> list[dict]:
    """Read a result ``.json`` (one object) or ``.jsonl`` (one per line).

    A torn last line (a run killed mid-write) is skipped; other malformed lines
    raise :class:`InputError` naming the line.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"result file not found: {p}")
    text = p.read_text(encoding="utf-8", errors="replace")
    stripped = text.strip()
    if not stripped:
        raise InputError(f"result file is empty: {p}")
    if stripped.startswith("{") and "\n" not in stripped:
        lines = [stripped]
    elif p.suffix == ".json":
        try:
            obj = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}: not valid JSON: {exc}") from None
        return [obj] if isinstance(obj, dict) else list(obj)
    else:
        lines = text.splitlines()
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines) and not text.endswith("\n"):
                continue  # torn final line of an interrupted run
            raise InputError(f"{p}:{i}: not valid JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise InputError(f"{p}:{i}: expected a JSON object")
        out.append(obj)
    return out
