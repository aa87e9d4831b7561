"""`dvm eval`: accuracy reports on pairs files, BOP scenes, multi-view sets and several references."""

from __future__ import annotations

import json
from pathlib import Path

import click

from dvmcli.cli.app import _console, _estimator, _progress, cli, estimation_options
from dvmcli.errors import InputError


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

    title = "detected boxes" + (" vs the given ones" if gt_rep else "")
    t = Table(title=f"{title} (hit rate: the top box at IoU >= 0.5; R@k: one of the best k)")
    cols = ("boxes", "pairs", "hit", "IoU", "R@5", "R@10", "t dir deg", "rot deg", "median")
    for col in cols:
        t.add_column(col)
    det = rep.get("detection") or {}

    def cell(d, key, fmt=".3f"):
        return "-" if not d or d.get(key) is None else f"{d[key]:{fmt}}"

    def row(label, d, r=None):
        if r is not None:  # a whole run: its own translation and rotation errors
            td = (r.get("translation_direction_deg") or {}).get("mean_deg")
            rot = (f"{r['method']['mean_deg']:.1f}", f"{r['method']['median_deg']:.1f}")
        else:  # a bin of the detected boxes
            td, rot = (d or {}).get("translation_direction_deg"), ("", "")
        td = "-" if td is None else f"{td:.2f}"
        t.add_row(label, str(d["n"]) if d else "-", cell(d, "hit_rate@0.5"), cell(d, "mean_iou"),
                  cell(d, "recall@5"), cell(d, "recall@10"), td, *rot)  # fmt: skip

    row("detected", det, rep)
    for name, d in det.get("by_size_px", {}).items():
        row(f"  object {name} px", d)
    for name, d in det.get("by_occlusion", {}).items():
        row(f"  occlusion {name}", d)
    if gt_rep is not None:
        row("given", None, gt_rep)
    _console().print(t)
    auc = (det.get("score") or {}).get("auroc_hit")
    if auc is not None:
        bins = ", ".join(f"{k}: {v['hit_rate']:.2f} ({v['n']})" for k, v in det["score"]["by_score"].items())
        _console().print(f"bbox.score tells hits from misses with AUROC {auc:.3f}; hit rate by score: {bins}")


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
