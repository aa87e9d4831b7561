"""Throughput of the batch engines, for `dvm bench --engine batch|ray`."""

from __future__ import annotations

from pathlib import Path

from dvmcli.batch.items import Item
from dvmcli.batch.local import run_local
from dvmcli.batch.writer import ResultsWriter

__all__ = ["bench_engines"]


def bench_engines(config, items: list[Item], runs: tuple[tuple[str, int], ...]) -> list[dict]:
    """Pairs/s of each engine run, start-up included: ``("local", n)`` is the local engine
    with ``n`` processes (1: this process, all cores; more: one thread each), ``("ray", n)``
    the Ray engine with ``n`` actors. The first run is the baseline of ``ratio_to_first``.

    Each run starts from nothing (its own estimator or workers, and a fresh local Ray for
    each Ray run), writes to a temporary file, and is timed end to end. The items run in
    the order given (:func:`~dvmcli.batch.example_items` orders each pass by reference).
    """
    import tempfile
    import time

    from dvmcli.api import Estimator

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for engine, n in runs:
            out = Path(tmp) / f"{engine}-{n}.jsonl"
            t0 = time.perf_counter()
            with open(out, "w", encoding="utf-8") as fh:
                writer = ResultsWriter(fh, set())
                if engine == "local" and n == 1:
                    est = Estimator.from_pretrained(config=config)
                    run_local(est, items, writer, lambda: None, reorder=False)
                elif engine == "local":
                    from dvmcli.batch.pool import run_processes

                    run_processes(config, items, writer, lambda: None, workers=n, reorder=False)
                else:
                    import ray

                    from dvmcli.batch.ray_engine import run_ray

                    run_ray(config, items, writer, lambda: None, actors=n, reorder=False)
                    ray.shutdown()
            wall = time.perf_counter() - t0
            rows.append({"engine": engine, "workers": n, "pairs": len(items), "wall_s": wall,
                         "pairs_per_s": len(items) / wall, "failed": writer.n_fail})  # fmt: skip
    base = rows[0]["pairs_per_s"]
    for r in rows:
        r["ratio_to_first"] = r["pairs_per_s"] / base
    return rows
