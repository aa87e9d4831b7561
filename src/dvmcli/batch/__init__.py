"""Batch estimation: work items, the results writer, the local engine, shards and merging.

An item is ``(id, spec)`` where ``spec`` is the keyword arguments of
:meth:`dvmcli.api.Estimator.__call__` as plain JSON values (paths as strings,
matrices as nested lists), or an :class:`~dvmcli.errors.InputError` for a
line that could not be read. Every engine hands its results to one
:class:`ResultsWriter`, which writes each id exactly once as a complete,
fsynced JSON line, so ``--resume`` after a kill at any moment finishes the
rest without loss or repetition.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from dvmcli.config import EstimatorConfig
from dvmcli.errors import InputError
from dvmcli.sizes import DEFAULT_INPUT_SIZE, working_size

__all__ = [
    "IMAGE_SUFFIXES",
    "ResultsWriter",
    "DuplicateId",
    "done_ids",
    "estimate_item",
    "folder_items",
    "group_by_reference",
    "jsonable",
    "merge_results",
    "pairs_items",
    "parse_shard",
    "pending_items",
    "plan_groups",
    "reference_order",
    "run_local",
    "safe_name",
    "shard_items",
]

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


MAX_GROUP = 16  # pairs per group at most, so that a long run of one reference still spreads over workers


def _reference_key(spec: dict | InputError) -> str | None:
    """What makes two items' reference crops the same: image, box and intrinsics (None: no reference)."""
    if not isinstance(spec, dict):
        return None
    return json.dumps([spec.get("ref"), spec.get("ref_bbox"), spec.get("K_ref")], sort_keys=True)


def reference_order(items: list[Item]) -> list[Item]:
    """``items`` with the pairs that share a reference (image, box and intrinsics) brought
    together: each reference's pairs at the place of its first, in input order among
    themselves; unreadable lines and duplicates keep their own place.

    A pairs file in any order then extracts each reference once (the feature cache keeps
    the latest crops); the results carry their ids, so their order is free.
    """
    buckets: dict[object, list[Item]] = {}
    for n, (pid, spec) in enumerate(items):
        key = _reference_key(spec)
        buckets.setdefault(("line", n) if key is None else key, []).append((pid, spec))
    return [it for bucket in buckets.values() for it in bucket]


def group_by_reference(
    items: list[Item], max_group: int = MAX_GROUP, reorder: bool = True
) -> list[list[Item]]:
    """The items in :func:`reference_order` (``reorder=False``: as given), as groups of at most
    ``max_group`` consecutive items that share a reference; unreadable lines and duplicates are
    groups of their own.

    An engine hands each group to one worker, whose feature cache then extracts the
    reference once for the whole group. Concatenated, the groups are
    ``reference_order(items)`` (or ``items``).
    """
    groups: list[list[Item]] = []
    last = None
    for pid, spec in reference_order(items) if reorder else items:
        key = _reference_key(spec)
        if groups and key is not None and key == last and len(groups[-1]) < max_group:
            groups[-1].append((pid, spec))
        else:
            groups.append([(pid, spec)])
        last = key
    return groups


def _longer_side(box) -> float | None:
    try:
        x0, y0, x1, y1 = (float(v) for v in box)
    except (TypeError, ValueError):
        return None
    return max(x1 - x0, y1 - y0)


@functools.lru_cache(maxsize=1024)
def _image_side(path: str) -> float:
    """The longer side of an image from its header alone, px (0: unreadable)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return float(max(im.size))
    except Exception:  # a bad file is the worker's error to report; here it only weighs nothing
        return 0.0


def full_size_pair(spec: dict | InputError, crop_scale: float = EstimatorConfig.crop_scale) -> bool:
    """Whether both of a pair's objects are large enough for full-size crops of the default
    rotation stage (:func:`dvmcli.sizes.working_size` at its input size): the only pairs its
    cascade's second extractor may run on, each several times the cost of another pair.

    The query needs its box (a detected box's size is not known in advance); a reference
    without one is its whole image.
    """
    if not isinstance(spec, dict) or spec.get("bbox") is None:
        return False
    q = _longer_side(spec["bbox"])
    r = _longer_side(spec["ref_bbox"]) if spec.get("ref_bbox") is not None else _image_side(str(spec["ref"]))
    if not q or not r:
        return False
    return working_size(min(q, r) * crop_scale, DEFAULT_INPUT_SIZE) >= DEFAULT_INPUT_SIZE


def plan_groups(
    items: list[Item], crop_scale: float = EstimatorConfig.crop_scale, reorder: bool = True
) -> list[list[Item]]:
    """:func:`group_by_reference`'s groups, those with the most :func:`full_size_pair` pairs
    first (ties in reference order): the order in which the engines run and write them.
    ``reorder=False``: the groups of consecutive items as given, in their order.

    Why: a batch ends when its slowest worker does. Started last, the group of a few costly
    pairs runs on one core while the others idle; started first, the cheap groups fill in
    around it. Duplicates and unreadable lines weigh nothing, so they come after the first
    line of their id.
    """
    if not reorder:
        return group_by_reference(items, reorder=False)
    groups = group_by_reference(items)
    weight = [sum(full_size_pair(spec, crop_scale) for _, spec in g) for g in groups]
    return [groups[i] for i in sorted(range(len(groups)), key=lambda i: -weight[i])]


def run_local(
    est, items: Iterable[Item], writer: ResultsWriter, advance: Callable[[], None], reorder: bool = True
) -> None:
    """Estimate the items one after the other in this process, in :func:`plan_groups` order
    (``reorder=False``: as given)."""
    for pid, spec in (it for g in plan_groups(list(items), est.config.crop_scale, reorder) for it in g):
        writer.write(estimate_item(est, pid, spec), repeat=isinstance(spec, DuplicateId))
        advance()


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


def example_items(n: int, pairs: Path | None = None) -> list[Item]:
    """``n`` pairs cycling over the lines of ``pairs`` (default: the bundled examples, with
    their ground-truth boxes), for benchmarks; ids get a running number so none repeats.

    Each pass over the file is in :func:`plan_groups` order on its own, so that engines given
    these items with ``reorder=False`` extract a reference once per pass, as a real run of
    the file would, but never find a pair's query in the feature cache from its earlier
    copy (which reordering the whole list would bring next to it).
    """
    pairs = Path(pairs) if pairs is not None else EXAMPLES / "pairs.jsonl"
    good = [(pid, spec) for pid, spec in pairs_items(pairs) if not isinstance(spec, InputError)]
    good = [it for g in plan_groups(good) for it in g]
    if not good:
        raise InputError(f"no readable pairs in {pairs}")
    return [(f"{good[i % len(good)][0]}-{i:05d}", good[i % len(good)][1]) for i in range(n)]
