"""Batch estimation: work items, the results writer, the order a batch runs in, the engines.

- :mod:`~dvmcli.batch.items`: what a folder or a pairs file holds, as ``(id, spec)`` items;
- :mod:`~dvmcli.batch.writer`: :class:`ResultsWriter`, each id written once as a complete,
  fsynced JSON line, so ``--resume`` after a kill finishes the rest without loss or repetition;
- :mod:`~dvmcli.batch.planning`: pairs grouped by reference, the largest first;
- :mod:`~dvmcli.batch.shards`: ``--shard K/N`` and merging the shards' results;
- engines: :mod:`~dvmcli.batch.local` (one process), :mod:`~dvmcli.batch.pool` (worker
  processes), :mod:`~dvmcli.batch.ray_engine` (Ray actors).
"""

from __future__ import annotations

from dvmcli.batch.items import EXAMPLES, IMAGE_SUFFIXES, Item, folder_items, jsonable, pairs_items, safe_name
from dvmcli.batch.local import run_local
from dvmcli.batch.planning import (
    MAX_GROUP,
    example_items,
    full_size_pair,
    group_by_reference,
    plan_groups,
    reference_order,
)
from dvmcli.batch.shards import merge_results, parse_shard, shard_items, shard_of
from dvmcli.batch.writer import DuplicateId, ResultsWriter, done_ids, estimate_item, pending_items

__all__ = [
    "EXAMPLES",
    "IMAGE_SUFFIXES",
    "MAX_GROUP",
    "DuplicateId",
    "Item",
    "ResultsWriter",
    "done_ids",
    "estimate_item",
    "example_items",
    "folder_items",
    "full_size_pair",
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
    "shard_of",
]
