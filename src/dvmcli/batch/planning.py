"""The order a batch runs in: pairs grouped by reference (its features are computed once),
the largest queries first; and the bundled examples cycled for benchmarks.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

from dvmcli.batch.items import EXAMPLES, Item, pairs_items
from dvmcli.config import EstimatorConfig
from dvmcli.errors import InputError
from dvmcli.sizes import DEFAULT_INPUT_SIZE, working_size

__all__ = [
    "MAX_GROUP",
    "example_items",
    "full_size_pair",
    "group_by_reference",
    "plan_groups",
    "reference_order",
]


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
