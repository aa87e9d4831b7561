"""`dvm bench` (timings and throughput) and `dvm info` (backends and bundled weights)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from dvmcli.cli.app import _estimator, cli, estimation_options
from dvmcli.errors import InputError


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
                   "on a 640x480 query, from nothing and with its reference seen before.")  # fmt: skip
@click.option("--pairs", "n_pairs", type=click.IntRange(1), default=240, show_default=True,
              help="--engine batch or ray: pairs to run (the pairs file's lines, cycled).")  # fmt: skip
@click.option("--pairs-file", "pairs_files", multiple=True, type=click.Path(path_type=Path, dir_okay=False),
              help="--engine batch or ray: the pairs to cycle (default: the bundled examples, with "
                   "their boxes); repeat it to bench several sets.")  # fmt: skip
@click.option("--baseline/--no-baseline", default=True, show_default=True,
              help="--engine batch: also run the SIFT baseline (matching --features sift) on the same "
                   "pairs with --workers processes, and report the ratio.")  # fmt: skip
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
    pairs_files,
    baseline,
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
    processes, and of the SIFT baseline in --workers processes on the same pairs (the
    ratio is ours over its); --engine ray adds 1 and 2 Ray actors. Start-up is included.
    """
    import statistics
    import time

    import numpy as np
    import torch

    from dvmcli.crop import crop_square
    from dvmcli.io.images import load_image

    if engine in ("batch", "ray"):
        from dataclasses import replace

        from dvmcli.batch import example_items
        from dvmcli.batch.bench import bench_engines

        if engine == "ray":
            from dvmcli.batch.ray_engine import ray_available

            if not ray_available():
                raise InputError("--engine ray needs the optional extra: pip install 'dvmcli[ray]'")
        est = _estimator(weights, detector, rotation, device, no_timings, features)  # bad options fail here
        if threads:
            torch.set_num_threads(threads)  # of the one-process run; workers and actors use 1 each
        runs = (("local", 1), ("local", workers)) + ((("ray", 1), ("ray", 2)) if engine == "ray" else ())
        rows = []
        for pf in pairs_files or (None,):
            items = example_items(n_pairs, pf)
            these = bench_engines(est.config, items, runs)
            if baseline and engine == "batch":
                sift = replace(est.config, rotation="matching", features="sift", fallback=None, weights=None)
                (b,) = bench_engines(sift, items, (("local", workers),))
                b["engine"] = "sift baseline"
                b["ratio_to_first"] = b["pairs_per_s"] / these[0]["pairs_per_s"]
                these.append(b)
                for r in these:
                    r["ratio_to_baseline"] = r["pairs_per_s"] / b["pairs_per_s"]
            for r in these:
                r["pairs_file"] = str(pf) if pf is not None else "bundled examples"
            rows += these
        if as_json:
            click.echo(json.dumps(rows, indent=2))
            return
        for r in rows:
            what = f"{r['engine']} x{r['workers']}"
            vs = f", {r['ratio_to_baseline']:.2f}x the SIFT baseline" if "ratio_to_baseline" in r else ""
            click.echo(f"{r['pairs_file']}: {what:18s} {r['pairs']} pairs in {r['wall_s']:.1f} s: "
                       f"{r['pairs_per_s']:.2f} pairs/s ({r['ratio_to_first']:.2f}x the first"
                       f"{vs})")  # fmt: skip
        return
    if threads:
        torch.set_num_threads(threads)
    from dvmcli.batch import EXAMPLES
    from dvmcli.io.pairs import read_pairs

    listed_file = EXAMPLES / "pairs.jsonl"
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
        det = est.detector(name)
        big = cv2.resize(query, (640, 480), interpolation=cv2.INTER_LINEAR)

        def step():
            if hasattr(det, "clear_cache"):
                det.clear_cache()  # time the reference's features too, as a single estimate pays them
            det(big, prompt=row.prompt, reference=ref, reference_box=r_box)

        def known_reference():  # a query of a batch whose reference an earlier pair has seen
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
        rc, rp = est.crop(ref, r_box)
        qc, qp = est.crop(query, q_box)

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
    if engine == "detect":
        known = timed(known_reference)
        res.update(known_reference_ms_median=statistics.median(known), known_reference_ms_min=min(known))
    if as_json:
        click.echo(json.dumps(res, indent=2))
        return
    for k, v in res.items():
        click.echo(f"{k}: {v:.2f}" if isinstance(v, float) else f"{k}: {v}")


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def info(as_json: bool) -> None:
    """Versions, backends and bundled weights."""
    from dvmcli.about import describe_installation

    data = describe_installation()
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
