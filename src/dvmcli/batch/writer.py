"""The batch results writer and what it writes.

Every engine hands its results to one :class:`ResultsWriter`, which writes each
id exactly once as a complete, fsynced JSON line, so ``--resume`` after a kill
at any moment finishes the rest without loss or repetition.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO

from dvmcli.batch.items import Item, safe_name
from dvmcli.errors import InputError

__all__ = ["DuplicateId", "ResultsWriter", "done_ids", "estimate_item", "pending_items"]


def done_ids(out: Path) -> set[str]:
    """Ids already in an output file; a torn last line is cut off first."""
    if not out.exists():
        return set()
    data = out.read_bytes()
    cut = data.rfind(b"\n") + 1
    if cut < len(data):
        with open(out, "r+b") as fh:
            fh.truncate(cut)
    ids = set()
    for line in data[:cut].decode("utf-8", errors="replace").splitlines():
        try:
            ids.add(str(json.loads(line)["id"]))
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    return ids


class DuplicateId(InputError):
    """A pairs-file line whose id an earlier line already has."""

    def __init__(self, pid: str, spec: dict | InputError) -> None:
        super().__init__(f"duplicate id {pid!r}")
        self.spec = spec if isinstance(spec, dict) else {}


def estimate_item(est, pid: str, spec: dict | InputError) -> dict:
    """One result record (validated) or the contract's error record; never raises for bad input."""
    from dvmcli.io.results import validate_result

    base = {"id": pid, "ref": None, "query": None}
    try:
        if isinstance(spec, DuplicateId) and spec.spec:
            base.update(ref=str(spec.spec["ref"]), query=str(spec.spec["query"]))
        if isinstance(spec, InputError):
            raise spec
        base.update(ref=str(spec["ref"]), query=str(spec["query"]))
        res = est(id=pid, **spec).to_dict()
        validate_result(res)
        return res
    except Exception as exc:  # one bad item must not stop the batch
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return {**base, "error": msg}


class ResultsWriter:
    """Writes each id once, as a complete fsynced line; duplicates in the input become errors."""

    def __init__(
        self,
        fh: IO[str],
        done: set[str],
        overlays: Path | None = None,
        on_fail: Callable[[str, str], None] | None = None,
        replace: bool = False,
    ) -> None:
        self.fh = fh
        self.replace = replace  # empty the file before the first record (it held an earlier run's)
        self.written: set[str] = set(done)  # ids on disk, from earlier runs and this one
        self.overlays = overlays
        self.on_fail = on_fail
        self.n_ok = self.n_fail = 0

    def write(self, rec: dict, repeat: bool = False) -> bool:
        """Append ``rec`` unless its id is already written (``repeat``: the error record of a
        duplicate input line, written all the same); True if written."""
        from dvmcli.io.results import append_jsonl

        pid = str(rec["id"])
        if pid in self.written and not repeat:
            return False
        self.written.add(pid)
        if self.replace:
            self.fh.seek(0)
            self.fh.truncate()
            self.replace = False
        append_jsonl(self.fh, rec)
        if rec.get("error") is None:
            self.n_ok += 1
            if self.overlays is not None:
                from dvmcli.viz import render_result, save_png

                save_png(self.overlays / f"{safe_name(pid)}.png", render_result(rec))
        else:
            self.n_fail += 1
            if self.on_fail:
                self.on_fail(pid, rec["error"])
        return True


def pending_items(items: Iterable[Item], done: set[str]) -> list[Item]:
    """Items still to do, in input order; a repeated id becomes a :class:`DuplicateId` item."""
    todo, seen = [], set()
    for pid, spec in items:
        if pid in done:
            continue
        todo.append((pid, DuplicateId(pid, spec) if pid in seen else spec))
        seen.add(pid)
    return todo
