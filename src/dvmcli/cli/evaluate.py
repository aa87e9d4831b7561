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
@click.option("--suite", type=click.Path(path_type=Path, file_okay=False), multiple=True,
              help="A set (a folder with pairs.jsonl and gt.jsonl) or a folder of sets; repeatable: "
                   "one table of every set.")  # fmt: skip
@click.option("--baseline", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="An earlier --suite report: the change per set, a Wilcoxon p and the flipped "
                   "pairs.")  # fmt: skip
@click.option("--markdown", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also write the --suite tables as markdown.")  # fmt: skip
@click.option("--results", type=click.Path(path_type=Path), default=None,
              help="Score these results instead of running the estimator (with --suite: a folder of "
                   "SET.jsonl).")  # fmt: skip
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Report JSON.")  # fmt: skip
@click.option("--plot", type=click.Path(path_type=Path, dir_okay=False), default=None, help="Histogram PNG.")
@click.option("--save-results", type=click.Path(path_type=Path), default=None,
              help="Also write the estimates (JSONL; with --suite: a folder, SET.jsonl a set).")  # fmt: skip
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
def eval_cmd(pairs, gt, bop, multiview, references, max_refs, suite, baseline, markdown, results, output,
             plot, save_results, num_pairs, seed, symmetric, no_boxes, compare_boxes, limit, name, weights,
             detector, rotation, features, device, no_timings) -> None:  # fmt: skip
    """Score the estimator (or given results) against ground truth, beside the identity baseline."""
    from dvmcli.eval.datasets import bop_pairs, load_gt, multiview_pairs
    from dvmcli.eval.metrics import score
    from dvmcli.eval.report import plot_histogram, run_pairs, write_report
    from dvmcli.io.results import load_results

    sources = [x is not None for x in (pairs, bop, multiview, references)] + [bool(suite)]
    if sum(sources) != 1:
        raise click.UsageError(
            "give exactly one of --pairs (with --gt), --bop, --multiview, --references or --suite"
        )
    if suite:
        if no_boxes or compare_boxes or plot is not None:
            raise click.UsageError("--suite runs each set as given: drop --no-boxes, --compare-boxes, --plot")

        def make():
            return _estimator(weights, detector, rotation, device, no_timings, features)

        _eval_suite(list(suite), baseline, markdown, results, save_results, limit, output, name, make)
        return
    if baseline is not None or markdown is not None:
        raise click.UsageError("--baseline and --markdown go with --suite")
    for opt, path in (("--results", results), ("--save-results", save_results)):
        if path is not None and path.is_dir():
            raise InputError(f"{opt} names a folder ({path}); without --suite it is one JSONL file")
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


def _eval_suite(folders, baseline, markdown, results, save_results, limit, output, name, make_estimator):
    from rich.table import Table

    from dvmcli.eval import suite as S
    from dvmcli.eval.report import write_report

    sets = S.find_sets(folders)
    base = None
    if baseline is not None:
        try:
            base = json.loads(Path(baseline).read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read the baseline report {baseline}: {exc}") from exc
        if not isinstance(base, dict) or "sets" not in base:
            raise InputError(f"{baseline} is not a suite report (no 'sets'): make it with dvm eval --suite")
    if results is not None and not Path(results).is_dir():
        raise InputError(f"--results with --suite names a folder of SET.jsonl files: {results} is not one")
    est = None if results is not None else make_estimator()
    label = name or ("results" if est is None else est.rotation.name)
    total = sum(len(s.rows(limit)[0]) for s in sets) if est is not None else 0
    with _progress() as progress:
        task = progress.add_task(f"suite {label}", total=total or None)

        def tick(set_name: str, n: int):
            progress.update(task, description=f"suite {label}: {set_name} ({n})")
            return lambda: progress.advance(task)

        parts = S.run_suite(est, sets, limit, results, save_results, tick)
    rep = {"name": label, "sets": parts}
    if est is not None:
        rep["model"] = {"rotation": est.rotation.name, "weights": est.rotation.weights_name}
    tables = [("rotation error by set, degrees (by true angle: mean / identity's mean (pairs))",
               S.summary_rows(rep)),
              ("confidence by set", S.calibration_rows(rep))]  # fmt: skip
    if base is not None:
        rep["baseline"] = {"name": base.get("name"), "file": str(baseline)}
        rep["comparison"] = S.compare_reports(rep, base)
        tables.append((f"against {baseline}", S.comparison_rows(rep["comparison"])))
    write_report(rep, output)
    con = _console()
    if not con.is_terminal:  # a log file: wide tables whole, not folded into 80 columns
        from rich.console import Console

        con = Console(stderr=True, width=220)
    for title, (head, rows) in tables:
        t = Table(title=title)
        for col in head:
            t.add_column(col)
        for row in rows:
            t.add_row(*row)
        con.print(t)
    if base is not None:
        flips = S.flips_markdown(rep["comparison"])
        con.print(
            "flipped pairs:\n" + flips if flips else "no pair flipped between an answer and the identity"
        )
    if markdown is not None:
        from dvmcli.io.results import atomic_write_text

        text = "".join(f"{title}\n\n" + S.markdown_table(*tab) + "\n" for title, tab in tables)
        if base is not None:
            text += "flipped pairs:\n\n" + (S.flips_markdown(rep["comparison"]) or "none\n")
        atomic_write_text(markdown, text)
    con.print(f"wrote {output}" + (f" and {markdown}" if markdown else ""))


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
