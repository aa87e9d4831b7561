"""Shards of a batch (``--shard K/N``) and the merge of their results files."""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable
from pathlib import Path

from dvmcli.batch.items import Item
from dvmcli.errors import InputError

__all__ = ["merge_results", "parse_shard", "shard_items", "shard_of"]


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` -> ``(K, N)`` with ``1 <= K <= N``."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m or not (1 <= int(m.group(1)) <= int(m.group(2))):
        raise InputError(f"shard: expected K/N with 1 <= K <= N (e.g. 2/8), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def shard_of(pid: str, n: int) -> int:
    """The shard (1..n) of an id: a hash of the id alone, so every run agrees without coordination."""
    h = int.from_bytes(hashlib.sha256(pid.encode("utf-8")).digest()[:8], "big")
    return h % n + 1


def shard_items(items: Iterable[Item], k: int, n: int) -> list[Item]:
    """The items of shard ``k`` of ``n``; the n shards partition the ids."""
    return [it for it in items if shard_of(it[0], n) == k]


def merge_results(inputs: list[Path], output: Path) -> dict:
    """Join shard outputs: every id once (the first complete line wins), torn lines dropped.

    Returns counts: ``{"ids", "duplicates", "errors", "torn"}``.
    """
    from dvmcli.io.results import atomic_write_text, dumps

    seen: dict[str, dict] = {}
    dup = torn = 0
    for p in inputs:
        if not Path(p).is_file():
            raise InputError(f"results file not found: {p}")
        for line in Path(p).read_text(encoding="utf-8", errors="replace").splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                pid = str(rec["id"])
            except (json.JSONDecodeError, KeyError, TypeError):
                torn += 1
                continue
            if pid in seen:
                dup += 1
                continue
            seen[pid] = rec
    atomic_write_text(output, "".join(dumps(r) + "\n" for r in seen.values()))
    errors = sum(1 for r in seen.values() if r.get("error") is not None)
    return {"ids": len(seen), "duplicates": dup, "errors": errors, "torn": torn}
