"""The local engine's worker processes: one estimator per process, one torch thread each.

Why processes: a pair's work is many small operations (LighterGlue's attention
over ~1,000 points, 512 px convolutions) that two torch threads in one process
share poorly; two processes of one thread each keep both cores busy. Workers
get the parent's :class:`~dvmcli.config.EstimatorConfig`, build their own
estimator once, and return result records; the parent writes them, in input
order, through the same :class:`~dvmcli.batch.ResultsWriter` as the one-process
engine, so ``--resume`` keeps its guarantees.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from dataclasses import asdict

from dvmcli.batch.items import Item
from dvmcli.batch.planning import plan_groups
from dvmcli.batch.writer import DuplicateId, ResultsWriter, estimate_item
from dvmcli.config import EstimatorConfig
from dvmcli.errors import InputError

__all__ = ["available_cores", "default_workers", "run_processes"]

# Below this many pairs per worker, the workers' start-up (torch and the weights,
# ~3 s each) costs more than a second process gains.
MIN_PAIRS_PER_WORKER = 16

_EST = None  # the worker process's estimator
_INIT_ERROR: Exception | None = None  # why it could not be built: every task raises it


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_workers(n_items: int, device: str = "cpu") -> int:
    """Workers for ``n_items`` pairs: one per core (at most 4), fewer for short runs, one on a GPU."""
    if device != "cpu":
        return 1
    return max(1, min(available_cores(), 4, n_items // MIN_PAIRS_PER_WORKER))


def _exit_with_parent(parent: int, every_s: float = 0.5) -> None:
    """End this worker once its parent is gone: a parent killed with SIGKILL cannot shut the
    pool down, and its workers would otherwise live on, idle, holding their models."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="dvm-parent-watch").start()


def _init_worker(config: dict, threads: int, parent: int) -> None:
    global _EST, _INIT_ERROR
    import atexit

    import torch

    from dvmcli.runtime import tune_allocator

    _exit_with_parent(parent)
    tune_allocator()
    # A worker's results are all back in the parent when it is told to stop, and tearing
    # down an interpreter that holds torch and the models took ~0.5 s of every batch's end;
    # the last atexit handler registered runs first and skips that.
    atexit.register(os._exit, 0)

    from dvmcli.api import Estimator

    torch.set_num_threads(threads)
    try:
        _EST = Estimator.from_pretrained(config=EstimatorConfig(**config))
    except Exception as exc:  # bad options or weights: the parent reports it as its own error
        _INIT_ERROR = exc


def _work(group: list[Item]) -> list[dict]:
    if _INIT_ERROR is not None:
        raise _INIT_ERROR
    return [estimate_item(_EST, pid, spec) for pid, spec in group]


def run_processes(
    config: EstimatorConfig,
    items: list[Item],
    writer: ResultsWriter,
    advance: Callable[[], None],
    *,
    workers: int = 2,
    threads_per_worker: int = 1,
    reorder: bool = True,
) -> None:
    """Estimate ``items`` in ``workers`` processes; results reach ``writer`` in
    :func:`~dvmcli.batch.plan_groups` order (``reorder=False``: as given).

    Raises:
        ValueError, InputError, WeightsError: what kept the workers from building their
            estimator from ``config`` (bad options or weights; nothing of theirs is written).
        InputError: a worker process died.
    """
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # spawn, not fork: a forked torch (OpenMP threads, open weights) is not safe to use.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_init_worker,
        initargs=(asdict(config), threads_per_worker, os.getpid()),
    ) as pool:  # fmt: skip
        # Pairs that share a reference go to one worker together (its feature cache then
        # extracts the reference once). Unreadable and duplicate lines need no worker, but
        # keep their place in that order.
        groups = plan_groups(items, config.crop_scale, reorder)
        futures = [None if isinstance(g[0][1], InputError) else pool.submit(_work, g) for g in groups]
        try:
            for group, fut in zip(groups, futures, strict=True):
                recs = [estimate_item(None, *group[0])] if fut is None else fut.result()
                for (_, spec), rec in zip(group, recs, strict=True):
                    writer.write(rec, repeat=isinstance(spec, DuplicateId))
                    advance()
        except BrokenProcessPool as exc:
            raise InputError(f"a batch worker process died ({exc}); rerun with --resume") from None
        finally:
            # On Ctrl-C or a dead worker, what is written stays; the rest is not started.
            for f in futures:
                if f is not None:
                    f.cancel()
