"""Batch work items: what a folder or a pairs file holds, as ``(id, spec)``.

An item is ``(id, spec)`` where ``spec`` is the keyword arguments of
:meth:`dvmcli.api.Estimator.__call__` as plain JSON values (paths as strings,
matrices as nested lists), or an :class:`~dvmcli.errors.InputError` for a
line that could not be read.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dvmcli.errors import InputError

__all__ = ["EXAMPLES", "IMAGE_SUFFIXES", "folder_items", "jsonable", "pairs_items", "safe_name"]


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


# The bundled example pairs of a source checkout (benchmarks cycle them).
EXAMPLES = Path(__file__).resolve().parents[3] / "examples"


Item = tuple[str, "dict | InputError"]


def jsonable(x: Any) -> Any:
    """Paths -> str, arrays -> nested lists, recursively (items must cross process boundaries)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def safe_name(pid: str) -> str:
    """A file name from an id that cannot leave its folder."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", pid).strip("._") or "item"
    return s[:120]


def folder_items(ref: Path, qdir: Path, common: dict) -> Iterator[Item]:
    """One item per image below ``qdir`` (sorted), id = path relative to it without suffix."""
    files = sorted(p for p in qdir.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {qdir}")
    for p in files:
        yield str(p.relative_to(qdir).with_suffix("")), jsonable({"ref": ref, "query": p, **common})


def pairs_items(pairs: Path) -> Iterator[Item]:
    """One item per line of a pairs file; unreadable lines become InputError items."""
    from dvmcli.io.pairs import read_pairs

    for lineno, spec, raw_id in read_pairs(pairs):
        if isinstance(spec, InputError):
            yield raw_id or f"line-{lineno}", spec
            continue
        yield spec.id, jsonable({
            "ref": spec.ref, "query": spec.query, "prompt": spec.prompt, "K": spec.K,
            "K_ref": spec.K_ref, "bbox": spec.bbox, "ref_bbox": spec.ref_bbox,
            "ref_rotation": spec.ref_rotation, "ref_depth": spec.ref_depth,
        })  # fmt: skip
