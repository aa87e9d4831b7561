"""The Ray engine of `dvm batch`: a Ray dataset of pairs through a pool of estimator actors.

Each actor builds one :class:`~dvmcli.api.Estimator` (weights loaded once) and
estimates one group of pairs per call (pairs that share a reference,
:func:`~dvmcli.batch.group_by_reference`, so the reference is extracted once);
results stream back to the driver in the groups' order and go through the same
:class:`~dvmcli.batch.ResultsWriter` as the local engine, so the output file and
``--resume`` keep their guarantees. Ray Data restarts an actor whose process
dies and runs its group again; the writer keeps
the first complete record of each id, so a retry is never written twice.

Without an address (and without ``RAY_ADDRESS``) a local Ray starts on this
machine; with one it joins that cluster. Needs the ``[ray]`` extra.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from dataclasses import asdict

from dvmcli.batch.items import Item
from dvmcli.batch.planning import plan_groups
from dvmcli.batch.writer import DuplicateId, ResultsWriter, estimate_item
from dvmcli.config import EstimatorConfig
from dvmcli.errors import InputError

__all__ = ["EstimatorActor", "ray_available", "run_ray"]


def ray_available() -> bool:
    """Whether the optional ``ray[data]`` dependency imports."""
    try:
        import ray  # noqa: F401
        import ray.data  # noqa: F401
    except ImportError:
        return False
    return True


class EstimatorActor:
    """One estimator per actor process; called on batches of ``{"group"}`` rows, each a JSON
    list of ``[id, spec]`` items; returns each group's result records as a JSON list."""

    def __init__(self, config: dict, threads: int) -> None:
        import torch

        from dvmcli.api import Estimator
        from dvmcli.runtime import tune_allocator

        tune_allocator()
        if threads > 0:
            torch.set_num_threads(threads)
        self.est = Estimator.from_pretrained(config=EstimatorConfig(**config))

    def __call__(self, batch: dict) -> dict:
        out = []
        for group in batch["group"]:
            recs = [estimate_item(self.est, str(pid), spec) for pid, spec in json.loads(str(group))]
            out.append(json.dumps(recs))
        return {"result": out}


def _init_ray(address: str | None) -> None:
    import ray

    if ray.is_initialized():
        return
    kw = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address or os.environ.get("RAY_ADDRESS"):
            ray.init(address=address or os.environ["RAY_ADDRESS"], **kw)
        else:
            ray.init(**kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"cannot start or join Ray ({address or 'local'}): {first}") from None


def run_ray(
    config: EstimatorConfig,
    items: list[Item],
    writer: ResultsWriter,
    advance: Callable[[], None],
    *,
    actors: int = 2,
    address: str | None = None,
    threads_per_actor: int = 1,
    reorder: bool = True,
) -> None:
    """Estimate ``items`` on ``actors`` Ray actors; results reach ``writer`` in
    :func:`~dvmcli.batch.plan_groups` order (``reorder=False``: as given)."""
    if not ray_available():
        raise InputError("the ray engine needs the optional extra: pip install 'dvmcli[ray]'")
    import ray.data

    planned = plan_groups(items, config.crop_scale, reorder)
    good = [g for g in planned if not isinstance(g[0][1], InputError)]
    groups = [{"group": json.dumps(g)} for g in good]
    results = iter(())
    if good:
        _init_ray(address)
        # Ray Data logs each dataset's plan and timing at INFO, and a warning that its progress bars
        # are off, to the terminal the CLI draws its own progress on; its errors still show.
        logging.getLogger("ray.data").setLevel(logging.ERROR)
        ctx = ray.data.DataContext.get_current()
        ctx.execution_options.preserve_order = True  # results in the groups' order, as the local engine's
        ctx.enable_progress_bars = False  # the CLI draws its own
        ds = ray.data.from_items(groups, override_num_blocks=min(len(groups), 4 * actors))
        ds = ds.map_batches(
            EstimatorActor,
            fn_constructor_kwargs={"config": asdict(config), "threads": threads_per_actor},
            batch_size=1,
            batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=actors),
            num_cpus=1,
        )
        rows = ds.iter_rows()
        results = (rec for row in rows for rec in json.loads(str(row["result"])))
    # Unreadable and duplicate lines need no worker; they keep their place in the output.
    for pid, spec in (it for g in planned for it in g):
        rec = estimate_item(None, pid, spec) if isinstance(spec, InputError) else next(results)
        writer.write(rec, repeat=isinstance(spec, DuplicateId))
        advance()
    next(results, None)  # let the dataset's iterator finish while Ray is still up
