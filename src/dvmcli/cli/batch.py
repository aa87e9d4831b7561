"""`dvm batch` (pairs files and folders through the local or Ray engine) and `dvm merge` (shards)."""

from __future__ import annotations

from pathlib import Path

import click

from dvmcli.cli.app import _console, _estimator, _estimator_config, _progress, cli, estimation_options
from dvmcli.errors import InputError


@cli.command()
@click.argument("ref", required=False, type=click.Path(path_type=Path, dir_okay=False))
@click.argument("query_dir", required=False, type=click.Path(path_type=Path, file_okay=False))
@click.option("--pairs", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Pairs file (JSONL), instead of REF QUERY_DIR.")  # fmt: skip
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Results, one JSON line per pair.")  # fmt: skip
@click.option("--overlays", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Folder for one overlay PNG per pair.")  # fmt: skip
@click.option("--resume", is_flag=True, help="Skip ids already in the output file and append.")
@click.option("--prompt", default=None, help="Folder mode: text naming the object.")
@click.option("--K", "K", default=None, help="Folder mode: query intrinsics.")
@click.option("--K-ref", "K_ref", default=None, help="Folder mode: reference intrinsics.")
@click.option("--ref-bbox", default=None, help="Folder mode: reference box.")
@click.option("--ref-rotation", default=None, help="Folder mode: JSON file with R_r.")
@click.option("--ref-depth", type=float, default=None, help="Folder mode: reference depth.")
@click.option("--engine", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: this process; ray: a pool of Ray actors (the [ray] extra).")  # fmt: skip
@click.option("--address", default=None, help="Ray cluster to join (default: $RAY_ADDRESS, else local).")
@click.option("--actors", type=click.IntRange(1), default=2, show_default=True, help="Ray actors.")
@click.option("--shard", default=None, metavar="K/N",
              help="Only shard K of N of the ids (by a hash); N runs cover every id once.")  # fmt: skip
@click.option("--workers", type=click.IntRange(0), default=0, show_default=True,
              help="Local engine processes (0: one per core, at most 4, one for fewer than 16 pairs "
                   "per worker or on a GPU).")  # fmt: skip
@click.option("--threads", type=click.IntRange(0), default=0, show_default=True,
              help="torch threads of each local process (0: the cores shared out); Ray actors use "
                   "1 each.")  # fmt: skip
@estimation_options
def batch(ref, query_dir, pairs, output, overlays, resume, prompt, K, K_ref, ref_bbox,
          ref_rotation, ref_depth, engine, address, actors, shard, workers, threads, weights, detector,
          rotation, features, device, no_timings) -> None:  # fmt: skip
    """Estimate many pairs: a pairs file (--pairs) or REF and a folder of queries."""
    from dvmcli.batch import (
        ResultsWriter,
        done_ids,
        folder_items,
        pairs_items,
        parse_shard,
        pending_items,
        run_local,
        shard_items,
    )  # fmt: skip
    from dvmcli.io.intrinsics import parse_K
    from dvmcli.io.pairs import parse_box, parse_rotation

    if (pairs is None) == (ref is None or query_dir is None):
        raise click.UsageError("give either --pairs PAIRS.jsonl or REF QUERY_DIR (not both)")
    if engine == "local" and (address is not None):
        raise click.UsageError("--address needs --engine ray")
    if engine == "ray" and workers:
        raise click.UsageError("--workers is for the local engine (the Ray engine has --actors)")
    if pairs is not None:
        items = list(pairs_items(pairs))
    else:
        if not ref.is_file():
            raise InputError(f"reference image not found: {ref}")
        if not query_dir.is_dir():
            raise InputError(f"query folder not found: {query_dir}")
        common = {
            "prompt": prompt,
            "K": parse_K(K) if K else None,
            "K_ref": parse_K(K_ref, what="K_ref") if K_ref else None,
            "ref_bbox": parse_box(ref_bbox, "ref_bbox") if ref_bbox else None,
            "ref_rotation": parse_rotation(ref_rotation) if ref_rotation else None,
            "ref_depth": ref_depth,
        }
        items = list(folder_items(ref, query_dir, common))
    if shard is not None:
        items = shard_items(items, *parse_shard(shard))
    config = _estimator_config(weights, detector, rotation, device, no_timings, features)
    done = done_ids(output) if resume else set()
    todo = pending_items(items, done)
    if engine == "local":
        from dvmcli.batch.pool import available_cores, default_workers

        workers = workers or default_workers(len(todo), device)
        threads = threads or max(1, available_cores() // workers)
    # Built here for this process and for the Ray engine: bad options fail before anything is
    # written. Worker processes build their own instead (a copy here would cost torch's import and
    # the models, about 2 s, before any worker starts): their first error is this command's, and an
    # earlier output file is replaced only when the first result arrives.
    pool = engine == "local" and workers > 1
    est = None if pool else _estimator(weights, detector, rotation, device, no_timings, features)
    if engine == "local" and workers == 1:
        import torch

        torch.set_num_threads(threads)
    if not resume and output.exists() and not pool:
        output.unlink()
    output.parent.mkdir(parents=True, exist_ok=True)
    console = _console()

    def failed(pid: str, msg: str) -> None:
        console.print(f"[red]failed[/] {pid}: {msg}", highlight=False, markup=True)

    with open(output, "a", encoding="utf-8") as fh, _progress() as progress:
        how = f"{engine}, {workers} processes" if pool else engine
        task = progress.add_task(f"pairs ({how})", total=len(todo))
        writer = ResultsWriter(fh, done, overlays, failed, replace=pool and not resume)
        advance = lambda: progress.advance(task)  # noqa: E731
        if pool:
            from dvmcli.batch.pool import run_processes

            run_processes(config, todo, writer, advance, workers=workers, threads_per_worker=threads)
        elif engine == "local":
            run_local(est, todo, writer, advance)
        else:
            from dvmcli.batch.ray_engine import run_ray

            run_ray(est.config, todo, writer, advance, actors=actors, address=address)
    n_skip = len(items) - len(todo)
    console.print(f"{writer.n_ok} ok, {writer.n_fail} failed, {n_skip} skipped (already done) -> {output}")
    if writer.n_fail:
        click.get_current_context().exit(1)


@cli.command()
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path, dir_okay=False))
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="The joined results file.")  # fmt: skip
@click.option("--pairs", type=click.Path(path_type=Path, dir_okay=False, exists=True), default=None,
              help="Check that every id of this pairs file is in the result exactly once.")  # fmt: skip
def merge(inputs, output, pairs) -> None:
    """Join the outputs of `dvm batch --shard K/N` runs: every id once."""
    from dvmcli.batch import merge_results, pairs_items

    counts = merge_results(list(inputs), output)
    msg = (f"{counts['ids']} ids ({counts['errors']} errors), {counts['duplicates']} duplicates dropped, "
           f"{counts['torn']} torn lines dropped -> {output}")  # fmt: skip
    _console().print(msg)
    if pairs is not None:
        from dvmcli.batch import done_ids

        want = {pid for pid, _ in pairs_items(pairs)}
        missing = sorted(want - done_ids(output))
        if missing:
            raise InputError(f"{len(missing)} ids of {pairs} are missing, e.g. {missing[:3]}")
        _console().print(f"all {len(want)} ids of {pairs} present once")
