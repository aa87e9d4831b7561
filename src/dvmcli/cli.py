"""The `dvm` command line: a thin Click layer over :mod:`dvmcli.api`.

Exit codes (CONTRACT.md): 0 all good; 1 some batch items failed (the others
are still written); 2 bad usage or bad input. Errors are one line on stderr.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from dvmcli import __version__
from dvmcli.errors import DvmError, InputError


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=_console(), transient=False,
    )  # fmt: skip


def _meta_option(*decls: str, help: str, **kw):
    """An option shared by every estimating command, kept in the context (see _store_meta)."""
    return click.option(*decls, default=None, expose_value=False, callback=_store_meta, help=help, **kw)


def estimation_options(f):
    """Options shared by `estimate` and `batch`."""
    opts = [
        click.option(
            "--weights", default=None, help="Weights of a learned rotation backend: path or bundled name."
        ),
        click.option(
            "--detector",
            default=None,
            help="Detector backend: lite (the default without --bbox), foundation, full-image, given.",
        ),
        _meta_option(
            "--ranking",
            type=click.Choice(["both", "prompt", "reference"]),
            help="Lite detector ranking (default both): prompt + objectness, reference features, or both.",
        ),
        _meta_option(
            "--detector-weights", help="Lite detector weights: path or bundled name (default detector-lite)."
        ),
        _meta_option(
            "--second-stage",
            type=click.IntRange(0),
            help="Lite detector: its best proposals that the second stage refines on a zoomed crop, "
            "verifies and re-ranks (default 7; 0: off).",
        ),
        click.option(
            "--detect-ref",
            is_flag=True,
            default=False,
            expose_value=False,
            callback=_store_meta,
            help="Without --ref-bbox, find the object in the reference too (from the prompt).",
        ),
        _meta_option(
            "--proposal-model",
            help="Foundation detector: a local OWLv2 or GroundingDINO folder (transformers).",
        ),
        _meta_option(
            "--ranker-model",
            help="Foundation detector: a local DINOv2 folder or facebookresearch .pth for re-ranking.",
        ),
        click.option(
            "--rotation",
            "rotation",
            default="fused",
            show_default=True,
            help="Rotation backend: fused (matcher, else network), matching, dvmnet.",
        ),
        click.option(
            "--features",
            default=None,
            help="Feature extractor of matching backends (xfeat, aliked-n16, disk, sift, ...).",
        ),
        _meta_option(
            "--fallback",
            type=click.Choice(["identity", "network", "matches"]),
            help="Fused backend, where the matcher is unsure: the identity (default), the voxel network, "
            "or the network with the matches that agree with it in 3-D.",
        ),
        _meta_option(
            "--precision",
            type=click.Choice(["auto", "fp32", "bf16"]),
            help="Matching backends: what the learned features and LightGlue compute in; auto "
            "(default): bf16 where the CPU has it natively, else fp32.",
        ),
        click.option("--device", default="cpu", show_default=True, type=click.Choice(["cpu", "cuda"])),
        click.option(
            "--no-timings",
            is_flag=True,
            help="Report timings as 0, so the same inputs give byte-identical JSON.",
        ),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _store_meta(ctx: click.Context, param: click.Parameter, value):
    """Keep an option shared by every estimating command in the context, not in each signature."""
    ctx.meta[f"dvm.{param.name}"] = value
    return value


def _estimator(weights, detector, rotation, device, no_timings=False, features=None):
    from dvmcli.api import Estimator

    meta = click.get_current_context().meta
    return Estimator.from_pretrained(
        weights=weights, rotation=rotation, detector=detector, device=device, record_timings=not no_timings,
        features=features, fallback=meta.get("dvm.fallback"), precision=meta.get("dvm.precision"),
        detector_ranking=meta.get("dvm.ranking"),
        detector_weights=meta.get("dvm.detector_weights"), proposal_model=meta.get("dvm.proposal_model"),
        detector_second_stage=meta.get("dvm.second_stage"),
        ranker_model=meta.get("dvm.ranker_model"),
        ref_detection="auto" if meta.get("dvm.detect_ref") else "never",
    )  # fmt: skip


class DvmGroup(click.Group):
    """A group whose every expected failure ends as one line and the contract's exit code."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        args = list(sys.argv[1:] if args is None else args)
        debug = "--debug" in args
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            click.echo(f"error: {_one_line(exc.format_message())}", err=True)
            sys.exit(exc.exit_code if exc.exit_code in (1, 2) else 2)
        except click.exceptions.Abort:
            click.echo("error: aborted", err=True)
            sys.exit(130)
        except (DvmError, ValueError, OSError) as exc:
            if debug:
                raise
            click.echo(f"error: {_one_line(exc)}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("error: interrupted", err=True)
            sys.exit(130)
        except Exception as exc:  # a bug, but still one line for the user
            if debug:
                raise
            click.echo(
                f"error: internal error ({type(exc).__name__}): {_one_line(exc)} (--debug shows where)",
                err=True,
            )
            sys.exit(2)
        sys.exit(rv if isinstance(rv, int) else 0)


@click.group(cls=DvmGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="dvm")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Relative pose of an unseen object from one reference photo (DVMNet++)."""
    ctx.obj = {"debug": debug}


# ---------------------------------------------------------------- estimate
@cli.command()
@click.argument("ref", type=click.Path(path_type=Path, dir_okay=False))
@click.argument("query", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--prompt", default=None, help="Text naming the object, e.g. 'red mug'.")
@click.option("--K", "K", default=None, help="Query intrinsics: JSON file or 'fx,fy,cx,cy'.")
@click.option("--K-ref", "K_ref", default=None, help="Reference intrinsics (default: --K if same size).")
@click.option("--bbox", default=None, help="Query box x0,y0,x1,y1 in pixels (skips detection).")
@click.option("--ref-bbox", default=None, help="Reference box x0,y0,x1,y1 (default: whole image).")
@click.option(
    "--ref-rotation", multiple=True, help="JSON file with R_r (3x3), to report R_q; once per reference."
)
@click.option(
    "--ref",
    "extra_refs",
    multiple=True,
    type=click.Path(path_type=Path, dir_okay=False),
    help="A further reference image (repeatable; give --ref-rotation for REF and each --ref).",
)
@click.option("--ref-depth", type=float, default=None, help="Reference object depth (metres).")
@estimation_options
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Write the result JSON here instead of stdout.")  # fmt: skip
@click.option("--overlay", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also write a PNG overlay with the box and axes.")  # fmt: skip
def estimate(ref, query, prompt, K, K_ref, bbox, ref_bbox, ref_rotation, extra_refs, ref_depth,
             weights, detector, rotation, features, device, no_timings, output, overlay) -> None:  # fmt: skip
    """Estimate the pose of the object in QUERY relative to REF (and further --ref views)."""
    from dvmcli.api import Reference
    from dvmcli.io.pairs import parse_rotation
    from dvmcli.io.results import atomic_write_text, pretty, validate_result

    est = _estimator(weights, detector, rotation, device, no_timings, features)
    if extra_refs:
        if len(ref_rotation) != 1 + len(extra_refs):
            raise click.UsageError(
                f"{1 + len(extra_refs)} references need as many --ref-rotation files, got {len(ref_rotation)}"
            )
        refs = [Reference(ref, parse_rotation(ref_rotation[0]), ref_bbox, K_ref, ref_depth)]
        refs += [
            Reference(p, parse_rotation(r), None, K_ref)
            for p, r in zip(extra_refs, ref_rotation[1:], strict=True)
        ]
        res = est.estimate_multi(refs, query, prompt=prompt, K=K, bbox=bbox, id=Path(query).stem)
    else:
        if len(ref_rotation) > 1:
            raise click.UsageError("several --ref-rotation files need as many references (--ref)")
        res = est(ref, query, prompt=prompt, K=K, K_ref=K_ref, bbox=bbox, ref_bbox=ref_bbox,
                  ref_rotation=ref_rotation[0] if ref_rotation else None, ref_depth=ref_depth,
                  id=Path(query).stem)  # fmt: skip
    d = res.to_dict()
    validate_result(d)
    text = pretty(d)
    if output is None:
        click.echo(text)
    else:
        atomic_write_text(output, text + "\n")
        _console().print(f"wrote {output}")
    if overlay is not None:
        from dvmcli.viz import render_result, save_png

        save_png(overlay, render_result(d))
        _console().print(f"wrote {overlay}")
    for w in res.warnings:
        _console().print(f"[yellow]warning:[/] {w}", highlight=False)


# ------------------------------------------------------------------- batch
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
    # Built here for the Ray engine too: bad options fail before any worker starts,
    # and the workers get this estimator's config.
    est = _estimator(weights, detector, rotation, device, no_timings, features)
    done = done_ids(output) if resume else set()
    if not resume and output.exists():
        output.unlink()
    output.parent.mkdir(parents=True, exist_ok=True)
    todo = pending_items(items, done)
    console = _console()
    if engine == "local":
        from dvmcli.batch.pool import available_cores, default_workers

        workers = workers or default_workers(len(todo), device)
        threads = threads or max(1, available_cores() // workers)
        if workers == 1:
            import torch

            torch.set_num_threads(threads)

    def failed(pid: str, msg: str) -> None:
        console.print(f"[red]failed[/] {pid}: {msg}", highlight=False, markup=True)

    with open(output, "a", encoding="utf-8") as fh, _progress() as progress:
        how = f"{engine}, {workers} processes" if engine == "local" and workers > 1 else engine
        task = progress.add_task(f"pairs ({how})", total=len(todo))
        writer = ResultsWriter(fh, done, overlays, failed)
        advance = lambda: progress.advance(task)  # noqa: E731
        if engine == "local" and workers > 1:
            from dvmcli.batch.pool import run_processes

            run_processes(est.config, todo, writer, advance, workers=workers, threads_per_worker=threads)
        elif engine == "local":
            run_local(est, todo, writer, advance)
        else:
            from dvmcli.batch.ray_engine import run_ray

            run_ray(est.config, todo, writer, advance, actors=actors, address=address)
    n_skip = len(items) - len(todo)
    console.print(f"{writer.n_ok} ok, {writer.n_fail} failed, {n_skip} skipped (already done) -> {output}")
    if writer.n_fail:
        click.get_current_context().exit(1)


# ------------------------------------------------------------------- merge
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


# --------------------------------------------------------------------- viz
@cli.command()
@click.argument("result", type=click.Path(path_type=Path, dir_okay=False, exists=True))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="PNG (one result) or folder (several). Default: beside RESULT.")  # fmt: skip
@click.option("--proposals", is_flag=True,
              help="Also draw the detector's other proposals faintly, with their scores.")  # fmt: skip
def viz(result: Path, output: Path | None, proposals: bool) -> None:
    """Draw overlays (box, axes, reference) from a result .json or .jsonl."""
    from dvmcli.batch import safe_name
    from dvmcli.io.results import load_results
    from dvmcli.viz import render_result, save_png

    results = [r for r in load_results(result) if not r.get("error")]
    if not results:
        raise InputError(f"{result}: no successful results to draw")
    base = result.resolve().parent
    if len(results) == 1 and (output is None or output.suffix.lower() == ".png"):
        out = output or result.with_suffix(".png")
        save_png(out, render_result(results[0], base, proposals))
        _console().print(f"wrote {out}")
        return
    folder = output or result.with_suffix("")
    if folder.suffix.lower() == ".png":
        raise InputError(f"{len(results)} results: give a folder, not a PNG file, with -o")
    n = 0
    for r in results:
        save_png(folder / f"{safe_name(str(r['id']))}.png", render_result(r, base, proposals))
        n += 1
    _console().print(f"wrote {n} overlays to {folder}")


# -------------------------------------------------------------------- eval
@cli.command(name="eval")
@click.option("--pairs", type=click.Path(path_type=Path, dir_okay=False), default=None, help="Pairs file.")
@click.option(
    "--gt", type=click.Path(path_type=Path, dir_okay=False), default=None, help="gt.jsonl for --pairs."
)
@click.option(
    "--bop", type=click.Path(path_type=Path, file_okay=False), default=None, help="A BOP scene folder."
)
@click.option("--multiview", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="A folder with cameras.jsonl (one static object).")  # fmt: skip
@click.option("--references", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="A `dvm synth` folder: error of R_q with 1..--max-refs references.")  # fmt: skip
@click.option("--max-refs", type=click.IntRange(1, 20), default=5, show_default=True,
              help="Most references per query (--references).")  # fmt: skip
@click.option("--results", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Score these results instead of running the estimator.")  # fmt: skip
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Report JSON.")  # fmt: skip
@click.option("--plot", type=click.Path(path_type=Path, dir_okay=False), default=None, help="Histogram PNG.")
@click.option("--save-results", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also write the estimates (JSONL).")  # fmt: skip
@click.option(
    "--num-pairs", type=click.IntRange(1), default=100, show_default=True, help="BOP/multi-view pairs."
)
@click.option("--seed", type=int, default=0, show_default=True, help="Pair sampling seed (BOP/multi-view).")
@click.option(
    "--symmetric", type=click.Choice(["ignore", "exclude", "aware"]), default="ignore", show_default=True
)
@click.option("--no-boxes", is_flag=True, help="Drop the pairs' query boxes, so the detector runs.")
@click.option("--compare-boxes", is_flag=True,
              help="Run with the pairs' query boxes and with detected ones; report both.")  # fmt: skip
@click.option("--limit", type=click.IntRange(1), default=None, help="Only the first N pairs.")
@click.option("--name", default=None, help="Label of the method in the report.")
@estimation_options
def eval_cmd(pairs, gt, bop, multiview, references, max_refs, results, output, plot, save_results, num_pairs,
             seed, symmetric, no_boxes, compare_boxes, limit, name, weights, detector, rotation, features,
             device, no_timings) -> None:  # fmt: skip
    """Score the estimator (or given results) against ground truth, beside the identity baseline."""
    from dvmcli.eval.datasets import bop_pairs, load_gt, multiview_pairs
    from dvmcli.eval.metrics import score
    from dvmcli.eval.report import plot_histogram, run_pairs, write_report
    from dvmcli.io.results import load_results

    sources = [x is not None for x in (pairs, bop, multiview, references)]
    if sum(sources) != 1:
        raise click.UsageError("give exactly one of --pairs (with --gt), --bop, --multiview or --references")
    if references is not None:
        _eval_references(references, max_refs, num_pairs, seed, output, name,
                         _estimator(weights, detector, rotation, device, no_timings, features))  # fmt: skip
        return
    if pairs is not None:
        if gt is None:
            raise click.UsageError("--pairs needs --gt")
        if not pairs.is_file():
            raise InputError(f"pairs file not found: {pairs}")
        base = pairs.resolve().parent
        rows = [json.loads(x) for x in pairs.read_text().splitlines() if x.strip()]
        gts = load_gt(gt)
    elif bop is not None:
        rows, gts = bop_pairs(bop, num_pairs, seed)
        base = bop.resolve()
    else:
        rows, gts = multiview_pairs(multiview, num_pairs, seed)
        base = multiview.resolve()
    if limit:
        rows = rows[:limit]
        keep = {str(r.get("id")) for r in rows}
        gts = [g for g in gts if str(g["id"]) in keep]
    if compare_boxes and (no_boxes or results is not None):
        raise click.UsageError("--compare-boxes runs the estimator twice itself: drop --no-boxes / --results")
    if compare_boxes and not all("bbox" in r for r in rows):
        raise InputError("--compare-boxes needs a query 'bbox' in every pair")
    gt_rep = None
    if compare_boxes:
        est = _estimator(weights, detector, rotation, device, no_timings, features)
        with _progress() as progress:
            task = progress.add_task("eval, given boxes", total=len(rows))
            gt_rep = score(run_pairs(est, rows, base, lambda: progress.advance(task)), gts, symmetric)
    if no_boxes or compare_boxes:
        rows = [{k: v for k, v in r.items() if k != "bbox"} for r in rows]
    if results is not None:
        res = load_results(results)
        label = name or "results"
    else:
        est = _estimator(weights, detector, rotation, device, no_timings, features)
        label = name or est.rotation.name
        with _progress() as progress:
            task = progress.add_task(f"eval {label}", total=len(rows))
            res = run_pairs(est, rows, base, lambda: progress.advance(task))
        if save_results is not None:
            from dvmcli.io.results import atomic_write_text, dumps

            atomic_write_text(save_results, "".join(dumps(r) + "\n" for r in res))
    rep = score(res, gts, symmetric)
    rep["name"] = label
    rep["source"] = str(pairs or bop or multiview)
    if gt_rep is not None:
        rep["given_boxes"] = {k: gt_rep[k] for k in ("method", "translation_direction_deg", "by_true_angle")}
    write_report(rep, output)
    if plot is not None:
        plot_histogram(rep, plot)
    from rich.table import Table

    t = Table(
        title=f"rotation error on {rep['source']} ({rep['method']['n']} pairs, {rep['failures']} failed)"
    )
    for col in ("method", "mean deg", "median deg", "Acc@15", "Acc@30"):
        t.add_column(col)
    table_rows = [(label, rep["method"]), ("identity", rep["identity_baseline"])]
    if rep["failures"]:
        table_rows.append(("identity, same pairs", rep["identity_on_scored"]))
    for lab, m in table_rows:
        if m["n"]:
            t.add_row(
                lab,
                f"{m['mean_deg']:.1f}",
                f"{m['median_deg']:.1f}",
                f"{m['acc15']:.2f}",
                f"{m['acc30']:.2f}",
            )
    _console().print(t)
    if gt_rep is not None or rep.get("detection"):
        _print_boxes(rep, gt_rep)
    _console().print(f"wrote {output}" + (f" and {plot}" if plot else ""))


def _print_boxes(rep: dict, gt_rep: dict | None) -> None:
    from rich.table import Table

    t = Table(title="detected boxes" + (" vs the given ones" if gt_rep else ""))
    for col in ("boxes", "hit rate (IoU>=0.5)", "mean IoU", "t direction deg", "rotation mean deg", "median"):
        t.add_column(col)
    det = rep.get("detection") or {}

    def row(label, r, d):
        td = r.get("translation_direction_deg") or {}
        t.add_row(label, f"{d['hit_rate@0.5']:.3f}" if d else "-", f"{d['mean_iou']:.3f}" if d else "-",
                  f"{td['mean_deg']:.2f}" if td else "-", f"{r['method']['mean_deg']:.1f}",
                  f"{r['method']['median_deg']:.1f}")  # fmt: skip

    row("detected", rep, det)
    if gt_rep is not None:
        row("given", gt_rep, None)
    _console().print(t)


def _eval_references(folder: Path, max_refs: int, n: int, seed: int, output: Path, name, est) -> None:
    from rich.table import Table

    from dvmcli.eval.references import reference_trials, run_references
    from dvmcli.eval.report import write_report

    trials = reference_trials(folder, n, max_refs, seed)
    label = name or est.rotation.name
    with _progress() as progress:
        task = progress.add_task(f"references {label}", total=len(trials))
        rep = run_references(est, trials, max_refs, lambda: progress.advance(task))
    rep.update(name=label, source=str(folder), seed=seed)
    write_report(rep, output)
    t = Table(title=f"query-rotation error vs references on {folder} ({len(trials)} queries)")
    for col in ("refs", f"{label} mean", "median", "Acc@30", "mean-of-refs baseline"):
        t.add_column(col)
    for row in rep["by_references"]:
        m, b = row["method"], row["baseline"]
        if m["n"]:
            t.add_row(str(row["k"]), f"{m['mean_deg']:.1f}", f"{m['median_deg']:.1f}", f"{m['acc30']:.2f}",
                      f"{b['mean_deg']:.1f}")  # fmt: skip
    _console().print(t)
    if rep["failures"]:
        _console().print(f"[yellow]{len(rep['failures'])} queries failed[/]; see {output}")
    _console().print(f"wrote {output}")


# ------------------------------------------------------------------- synth
@cli.command()
@click.argument("out_dir", type=click.Path(path_type=Path, file_okay=False))
@click.option("--split", type=click.Choice(["train", "test"]), default="train", show_default=True,
              help="Object split; train and test never share an object.")  # fmt: skip
@click.option("--objects", type=click.IntRange(1), default=50, show_default=True, help="Objects to render.")
@click.option("--views", type=click.IntRange(2), default=8, show_default=True, help="Orbit views per object.")
@click.option("--pairs-per-object", type=click.IntRange(1), default=8, show_default=True)
@click.option("--size", type=click.IntRange(32, 1024), default=128, show_default=True, help="Image side, px.")
@click.option(
    "--scenes", type=click.IntRange(0), default=0, show_default=True, help="Cluttered detector scenes."
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes.")
def synth(out_dir, split, objects, views, pairs_per_object, size, scenes, seed, workers) -> None:
    """Render object-centred views and cluttered scenes with exact ground truth."""
    from dvmcli.synth.dataset import SynthConfig, synthesise

    cfg = SynthConfig(split=split, objects=objects, views=views, pairs_per_object=pairs_per_object,
                      size=size, scenes=scenes, seed=seed, workers=workers)  # fmt: skip
    with _progress() as progress:
        task = progress.add_task(f"rendering {split}", total=None)

        def tick(n: int, total: int) -> None:
            progress.update(task, completed=n, total=total)

        meta = synthesise(out_dir, cfg, tick)
    _console().print(
        f"{meta['views']} views of {len(meta['objects'])} objects, {meta['pairs']} pairs, "
        f"{meta['scenes']} scenes in {meta['wall_s']:.1f} s ({meta['images_per_s']} images/s) -> {out_dir}"
    )


# ------------------------------------------------------------------- train
@cli.command()
@click.option("--config", "config_file", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              default=None, help="JSON file of TrainConfig fields (flags override it).")  # fmt: skip
@click.option("--data", multiple=True, type=click.Path(path_type=Path, file_okay=False, exists=True),
              help="Synth folder(s) of the train split.")  # fmt: skip
@click.option("--val-data", multiple=True, type=click.Path(path_type=Path, file_okay=False, exists=True),
              help="Synth folder(s) of the test split for held-out curves.")  # fmt: skip
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Run folder (resumes from its last.pt).")  # fmt: skip
@click.option("--model", default=None, help="Model config name (lite, croco-b).")
@click.option("--set", "overrides", multiple=True, help="Model config override, e.g. --set head=regression.")
@click.option("--init", default=None, help="Weights to start from.")
@click.option("--grow", is_flag=True, default=None,
              help="--init may be a shallower model: the blocks it lacks start as identities.")  # fmt: skip
@click.option("--steps", type=click.IntRange(1), default=None)
@click.option("--batch", type=click.IntRange(1), default=None)
@click.option("--lr", type=float, default=None)
@click.option("--seed", type=int, default=None)
@click.option("--threads", type=click.IntRange(0), default=None)
@click.option("--time-limit", "time_limit_s", type=float, default=None, help="Stop and save after seconds.")
@click.option("--corr-weight", type=float, default=None, help="Weight of the voxel-correspondence loss.")
@click.option("--corr-kind", type=click.Choice(["ce", "l2"]), default=None,
              help="Its form: cross-entropy of the assignment (ce) or expected-position L2.")  # fmt: skip
@click.option("--surface-weight", type=float, default=None,
              help="Weight of matching co-visible mesh surface points (3-D supervision).")  # fmt: skip
@click.option("--occupancy-weight", type=float, default=None,
              help="Weight of objectness against the voxels the mesh surface crosses.")  # fmt: skip
@click.option("--token-weight", type=float, default=None,
              help="Weight of 2-D token matching of co-visible surface points.")  # fmt: skip
@click.option("--pretext", is_flag=True, default=None,
              help="First stage: encoder + cross-attention only (token, completion losses).")  # fmt: skip
@click.option("--completion-weight", type=click.FloatRange(0), default=None,
              help="With --pretext: weight of CroCo's masked cross-view completion.")  # fmt: skip
@click.option("--mask-ratio", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=None,
              help="Share of the query's tokens masked for completion (default 0.9).")  # fmt: skip
@click.option("--curriculum", nargs=2, type=(float, int), default=None, metavar="START_DEG STEPS",
              help="Grow the cap on pair rotation from START_DEG to 180 over STEPS.")  # fmt: skip
@click.option("--roll-prob", type=float, default=None, help="Chance of rolling the query crop in-plane.")
@click.option("--temperature-anneal", nargs=2, type=(float, int), default=None, metavar="START STEPS",
              help="Anneal the assignment temperature from START to the model's over STEPS.")  # fmt: skip
def train(config_file, data, val_data, out, model, overrides, init, grow, steps, batch, lr, seed, threads,
          time_limit_s, corr_weight, corr_kind, surface_weight, occupancy_weight, token_weight, pretext,
          completion_weight, mask_ratio, curriculum, roll_prob, temperature_anneal) -> None:  # fmt: skip
    """Train the rotation network on `dvm synth` data (resumable; torchrun for DDP)."""
    import dataclasses

    from dvmcli.rotation.network import CONFIGS, DVMNetConfig
    from dvmcli.train.loop import TrainConfig
    from dvmcli.train.loop import train as run_train

    fields = {}
    if config_file is not None:
        try:
            fields = json.loads(config_file.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{config_file}: not valid JSON: {exc}") from None
        valid = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = set(fields) - valid
        if unknown:
            raise InputError(f"{config_file}: unknown fields {sorted(unknown)}; valid: {sorted(valid)}")
    flags = {"data": tuple(map(str, data)) or None, "val_data": tuple(map(str, val_data)) or None,
             "out": str(out) if out else None, "model": model, "init": init, "grow": grow, "steps": steps,
             "batch": batch, "lr": lr, "seed": seed, "threads": threads, "time_limit_s": time_limit_s,
             "corr_weight": corr_weight, "corr_kind": corr_kind, "roll_prob": roll_prob,
             "surface_weight": surface_weight, "occupancy_weight": occupancy_weight,
             "token_weight": token_weight, "pretext": pretext, "completion_weight": completion_weight,
             "mask_ratio": mask_ratio}  # fmt: skip
    if curriculum is not None:
        flags["curriculum_start_deg"], flags["curriculum_steps"] = curriculum
    if temperature_anneal is not None:
        flags["temperature_start"], flags["temperature_steps"] = temperature_anneal
    fields.update({k: v for k, v in flags.items() if v is not None})
    for key in ("data", "val_data"):
        if key in fields:
            fields[key] = tuple(fields[key])
    mo = dict(fields.get("model_overrides", {}))
    types = {f.name: f.type for f in dataclasses.fields(DVMNetConfig)}
    for item in overrides:
        k, sep, v = item.partition("=")
        if not sep or k not in types:
            raise InputError(f"--set {item!r}: expected FIELD=VALUE with FIELD in {sorted(types)}")
        base = getattr(CONFIGS["lite"], k)
        mo[k] = type(base)(v) if not isinstance(base, bool) else v.lower() in ("1", "true", "yes")
    fields["model_overrides"] = mo
    cfg = TrainConfig(**fields)
    if not cfg.data:
        raise InputError("no training data: give --data DIR (made by `dvm synth --split train`)")
    if cfg.model not in CONFIGS:
        raise InputError(f"unknown model {cfg.model!r}; valid names: {', '.join(sorted(CONFIGS))}")
    if cfg.corr_kind not in ("ce", "l2"):
        raise InputError(f"unknown corr_kind {cfg.corr_kind!r}; valid: ce, l2")
    if cfg.pretext and cfg.token_weight <= 0 and cfg.completion_weight <= 0:
        raise InputError("--pretext trains on token matching or completion: give --token-weight > 0 "
                         "or --completion-weight > 0")  # fmt: skip
    if cfg.completion_weight > 0 and not cfg.pretext:
        raise InputError("--completion-weight is a pretext loss: add --pretext")
    if cfg.completion_weight > 0:
        from dvmcli.train.pretext import masked_count

        try:
            masked_count(
                cfg.mask_ratio, dataclasses.replace(CONFIGS[cfg.model], **cfg.model_overrides).grid ** 2
            )
        except ValueError as exc:
            raise InputError(f"--mask-ratio: {exc}") from None
    if cfg.grow and not cfg.init:
        raise InputError("--grow deepens the model given by --init: give --init WEIGHTS")
    with _progress() as progress:
        task = progress.add_task("training", total=cfg.steps)

        def tick(step: int, total: int, rec: dict) -> None:
            extra = f" val {rec['val']['mean_deg']:.1f} deg" if "val" in rec else ""
            if "token_top1" in rec:
                extra += f" token top-1 {rec['token_top1']:.2f}"
            if "completion" in rec:
                extra += f" completion {rec['completion']:.3f}"
            desc = f"loss {rec['loss']:.3f} {rec['pairs_per_s']:.0f} pairs/s{extra}"
            progress.update(task, completed=step, description=desc)

        summary = run_train(cfg, tick)
    _console().print(f"trained to step {summary['steps']}; weights in {summary['out']}/model.safetensors")


# ---------------------------------------------------------- train-detector
@cli.command(name="train-detector")
@click.argument("scenes", nargs=-1, required=True,
                type=click.Path(path_type=Path, file_okay=False, exists=True))  # fmt: skip
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Weights file to write (.safetensors).")  # fmt: skip
@click.option("--steps", type=click.IntRange(0), default=5000, show_default=True,
              help="Head training steps; 0 keeps the head of --init and refits the rankers.")  # fmt: skip
@click.option("--batch", type=click.IntRange(1), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(0, min_open=True), default=2e-3, show_default=True)
@click.option("--time-budget", type=click.FloatRange(0, min_open=True), default=None,
              help="Stop the head's training after this many seconds.")  # fmt: skip
@click.option("--rank-pairs", type=click.IntRange(1), default=1500, show_default=True,
              help="Scene pairs whose proposals fit the rankers.")  # fmt: skip
@click.option("--app-steps", type=click.IntRange(0), default=1500, show_default=True,
              help="Appearance-head steps; 0 keeps the one of --init.")  # fmt: skip
@click.option("--app-pairs", type=click.IntRange(1), default=4000, show_default=True,
              help="Scene pairs the appearance head learns from.")  # fmt: skip
@click.option("--target-steps", type=click.IntRange(0), default=3000, show_default=True,
              help="Target-head steps (proposals of the reference's object); 0 keeps --init's.")  # fmt: skip
@click.option("--target-pairs", type=click.IntRange(1), default=8000, show_default=True,
              help="Scene pairs the target head learns from.")  # fmt: skip
@click.option("--rank-hidden", type=click.IntRange(0), default=16, show_default=True,
              help="Hidden units of the listwise rankers; 0: logistic regressions.")  # fmt: skip
@click.option("--refine-steps", type=click.IntRange(0), default=0, show_default=True,
              help="Refinement-head steps (the second stage); 0 keeps --init's, if any.")  # fmt: skip
@click.option("--refine-pairs", type=click.IntRange(1), default=8000, show_default=True,
              help="Scene pairs after the rank pairs that the refinement head learns from.")  # fmt: skip
@click.option("--verify-steps", type=click.IntRange(0), default=0, show_default=True,
              help="Verifier steps (the second stage's identity check); 0 keeps --init's.")  # fmt: skip
@click.option("--verify-pairs", type=click.IntRange(1), default=30000, show_default=True,
              help="Scene pairs after the rank pairs that the verifier learns from.")  # fmt: skip
@click.option("--init", default=None, help="Start from these lite-detector weights (path or bundled name).")
@click.option("--cache", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Cache file of the head's inputs: read if it exists, else written.")  # fmt: skip
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=click.IntRange(0), default=0, show_default=True,
              help="torch threads; 0: default.")  # fmt: skip
def train_detector(scenes, output, steps, batch, lr, time_budget, rank_pairs, app_steps, app_pairs,
                   target_steps, target_pairs, rank_hidden, refine_steps, refine_pairs, verify_steps,
                   verify_pairs, init, cache, seed, threads) -> None:  # fmt: skip
    """Train the lite detector (proposal, appearance, target and refinement heads, verifier,
    rankers) on `dvm synth --scenes`."""
    import torch

    from dvmcli.train.detector import train_lite_detector

    if output.suffix != ".safetensors":
        raise InputError(f"--output must be a .safetensors file, got {output}")
    if threads:
        torch.set_num_threads(threads)
    with _progress() as progress:
        tasks: dict[str, int] = {}

        def tick(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = progress.add_task(stage, total=total)
            progress.update(tasks[stage], completed=done)

        try:
            summary = train_lite_detector(list(scenes), output, steps, batch, lr, time_budget, rank_pairs,
                                          seed, init, cache, app_steps, app_pairs, target_steps,
                                          target_pairs, rank_hidden, refine_steps, refine_pairs,
                                          verify_steps=verify_steps, verify_pairs=verify_pairs,
                                          progress=tick)  # fmt: skip
        except ValueError as exc:
            raise InputError(str(exc)) from None
    _console().print(json.dumps(summary, indent=1))
    _console().print(f"wrote {output}")


# ------------------------------------------------------------------- bench
@cli.command()
@click.option(
    "--runs", type=click.IntRange(1), default=20, show_default=True, help="Timed runs (after 3 warm-ups)."
)
@click.option(
    "--threads", type=click.IntRange(0), default=0, show_default=True, help="torch threads; 0: default."
)
@click.option(
    "--config", "model_config", default=None, help="Time a randomly initialised DVMNet config instead."
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--engine", type=click.Choice(["pair", "batch", "ray", "detect"]), default="pair",
              show_default=True,
              help="pair: time one pair; batch: pairs/s of the local engine in one process and in "
                   "--workers processes; ray: the same and 1 and 2 Ray actors; detect: the detector "
                   "on a 640x480 query.")  # fmt: skip
@click.option("--pairs", "n_pairs", type=click.IntRange(1), default=240, show_default=True,
              help="--engine batch or ray: pairs to run (the pairs file's lines, cycled).")  # fmt: skip
@click.option("--pairs-file", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="--engine batch or ray: the pairs to cycle (default: the bundled examples, with "
                   "their boxes).")  # fmt: skip
@click.option("--workers", type=click.IntRange(2), default=2, show_default=True,
              help="--engine batch or ray: the local engine's processes in the second run.")  # fmt: skip
@click.option(
    "--example",
    default="duck",
    show_default=True,
    help="--engine pair or detect: the bundled example to time (an id of examples/pairs.jsonl).",
)
@estimation_options
def bench(
    runs,
    threads,
    model_config,
    as_json,
    engine,
    n_pairs,
    pairs_file,
    workers,
    example,
    weights,
    detector,
    rotation,
    features,
    device,
    no_timings,
) -> None:
    """Time one pair: the rotation backend alone and the whole estimate (a bundled example, --example).

    With --engine batch: pairs/s of the local engine in one process and in --workers
    processes; --engine ray adds 1 and 2 Ray actors. Start-up is included.
    """
    import statistics
    import time

    import numpy as np
    import torch

    from dvmcli.crop import crop_square
    from dvmcli.io.images import load_image

    if engine in ("batch", "ray"):
        from dvmcli.batch import bench_engines, example_items

        if engine == "ray":
            from dvmcli.batch.ray_engine import ray_available

            if not ray_available():
                raise InputError("--engine ray needs the optional extra: pip install 'dvmcli[ray]'")
        est = _estimator(weights, detector, rotation, device, no_timings, features)  # bad options fail here
        if threads:
            torch.set_num_threads(threads)  # of the one-process run; workers and actors use 1 each
        runs = (("local", 1), ("local", workers)) + ((("ray", 1), ("ray", 2)) if engine == "ray" else ())
        rows = bench_engines(est.config, example_items(n_pairs, pairs_file), runs)
        if as_json:
            click.echo(json.dumps(rows, indent=2))
            return
        for r in rows:
            what = f"{r['engine']} x{r['workers']}"
            click.echo(f"{what:9s} {r['pairs']} pairs in {r['wall_s']:.1f} s: {r['pairs_per_s']:.2f} pairs/s "
                       f"({r['ratio_to_first']:.2f}x the first)")  # fmt: skip
        return
    if threads:
        torch.set_num_threads(threads)
    from dvmcli.io.pairs import read_pairs

    listed_file = Path(__file__).resolve().parents[2] / "examples" / "pairs.jsonl"
    listed = {}
    if listed_file.is_file():
        listed = {spec.id: spec for _, spec, _ in read_pairs(listed_file) if not isinstance(spec, Exception)}
    if example not in listed:
        names = ", ".join(sorted(listed)) or f"none (no {listed_file})"
        raise InputError(f"unknown example {example!r}; bundled examples: {names}")
    row = listed[example]
    ref, query = load_image(row.ref), load_image(row.query)
    K, q_box, r_box = row.K, row.bbox, row.ref_bbox
    if engine == "detect":
        import cv2

        est = _estimator(weights, detector, rotation, device, no_timings, features)
        name = detector or est.config.default_detector
        det = est._detector(name)
        big = cv2.resize(query, (640, 480), interpolation=cv2.INTER_LINEAR)

        def step():
            if hasattr(det, "clear_cache"):
                det.clear_cache()  # time the reference's features too, as a single estimate pays them
            det(big, prompt=row.prompt, reference=ref, reference_box=r_box)

        label = f"{name} detector, 640x480 query (the {example} example upscaled), reference box given"
        full = None
    elif model_config is not None:
        from dvmcli.rotation.network import CONFIGS, DVMNet, normalise_images

        if model_config not in CONFIGS:
            raise InputError(f"unknown config {model_config!r}; valid names: {', '.join(sorted(CONFIGS))}")
        net = DVMNet(CONFIGS[model_config]).eval().to(device)
        S = net.cfg.img_size
        crops = np.stack([crop_square(im, (0, 0, im.shape[1], im.shape[0]), S)[0] for im in (ref, query)])
        x = normalise_images(torch.from_numpy(crops)).to(device)

        def step():
            with torch.inference_mode():
                net(x[:1], x[1:])

        label = f"DVMNet {model_config} (random weights), network only"
        full = None
    else:
        est = _estimator(weights, detector, rotation, device, features=features)
        S = est.rotation.input_size
        rc, rp = crop_square(ref, r_box, S)
        qc, qp = crop_square(query, q_box, S)

        forget = getattr(est.rotation, "clear_cache", lambda: None)  # time each pair from nothing

        def step():
            forget()
            est.rotation(rc, qc, rp.crop_K(K), qp.crop_K(K))

        def full():
            forget()
            est(ref, query, K=K, bbox=q_box, ref_bbox=r_box)

        label = f"{est.rotation.name} rotation backend, the {example} example"

    def timed(fn) -> list[float]:
        for _ in range(3):
            fn()
        out = []
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1e3)
        return out

    rot = timed(step)
    key = "detect" if engine == "detect" else "rotation"
    res = {"what": label, "threads": torch.get_num_threads(), "runs": runs,
           f"{key}_ms_median": statistics.median(rot), f"{key}_ms_min": min(rot)}  # fmt: skip
    if full is not None:
        tot = timed(full)
        res.update(total_ms_median=statistics.median(tot), total_ms_min=min(tot))
    if as_json:
        click.echo(json.dumps(res, indent=2))
        return
    for k, v in res.items():
        click.echo(f"{k}: {v:.2f}" if isinstance(v, float) else f"{k}: {v}")


# -------------------------------------------------------------------- info
@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def info(as_json: bool) -> None:
    """Versions, backends and bundled weights."""
    import platform

    import cv2
    import numpy
    import torch

    from dvmcli.detect import DETECTORS
    from dvmcli.detect import register_builtin_backends as register_detectors
    from dvmcli.features import EXTRACTORS, MATCHERS
    from dvmcli.features import register_builtin_backends as register_features
    from dvmcli.features.sources import describe_sources
    from dvmcli.rotation import ROTATIONS, register_builtin_backends
    from dvmcli.weights import bundled_weights, sha256_file

    register_builtin_backends()
    register_features()
    register_detectors()

    data = {
        "dvmcli": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "opencv": cv2.__version__,
        "cuda_available": torch.cuda.is_available(),
        "rotation_backends": ROTATIONS.describe(),
        "detectors": DETECTORS.describe(),
        "feature_extractors": EXTRACTORS.describe(),
        "feature_matchers": MATCHERS.describe(),
        "feature_weights": describe_sources(),
        "weights": {n: {"path": str(p), "sha256": sha256_file(p)} for n, p in bundled_weights().items()},
    }
    if as_json:
        click.echo(json.dumps(data, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    for k in ("dvmcli", "python", "torch", "numpy", "opencv", "cuda_available"):
        con.print(f"[bold]{k}[/]: {data[k]}", highlight=False)
    for title, key in (
        ("rotation backends", "rotation_backends"),
        ("detectors", "detectors"),
        ("feature extractors", "feature_extractors"),
        ("feature matchers", "feature_matchers"),
    ):
        t = Table(title=title)
        t.add_column("name")
        t.add_column("what")
        for n, h in data[key].items():
            t.add_row(n, h)
        con.print(t)
    t = Table(title="pretrained feature weights (from PyPI wheels)")
    for col in ("name", "wheel", "file", "sha256", "licence"):
        t.add_column(col)
    for n, w in data["feature_weights"].items():
        t.add_row(n, w["wheel"], w["file"], (w["sha256"] or "not installed")[:16], w["licence"])
    con.print(t)
    t = Table(title="bundled weights")
    t.add_column("name")
    t.add_column("sha256")
    t.add_column("path")
    for n, w in data["weights"].items():
        t.add_row(n, w["sha256"][:16], w["path"])
    con.print(t if data["weights"] else "bundled weights: none")


# -------------------------------------------------------------------- main
def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> None:
    """Entry point of the `dvm` script."""
    cli.main(args=argv, prog_name="dvm")


if __name__ == "__main__":  # pragma: no cover
    main()
