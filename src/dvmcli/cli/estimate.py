"""`dvm estimate` (one pair, to JSON and an overlay) and `dvm viz` (overlays of results)."""

from __future__ import annotations

from pathlib import Path

import click

from dvmcli.cli.app import _console, _estimator, cli, estimation_options
from dvmcli.errors import InputError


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
