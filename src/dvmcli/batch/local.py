"""The one-process engine: every item in planned order, through the results writer."""

from __future__ import annotations

from collections.abc import Callable, Iterable

from dvmcli.batch.items import Item
from dvmcli.batch.planning import plan_groups
from dvmcli.batch.writer import DuplicateId, ResultsWriter, estimate_item

__all__ = ["run_local"]


def run_local(
    est, items: Iterable[Item], writer: ResultsWriter, advance: Callable[[], None], reorder: bool = True
) -> None:
    """Estimate the items one after the other in this process, in :func:`plan_groups` order
    (``reorder=False``: as given)."""
    for pid, spec in (it for g in plan_groups(list(items), est.config.crop_scale, reorder) for it in g):
        writer.write(estimate_item(est, pid, spec), repeat=isinstance(spec, DuplicateId))
        advance()
