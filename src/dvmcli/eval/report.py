"""Running an estimator over evaluation pairs, writing reports and histograms."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dvmcli.io.pairs import parse_pair

__all__ = ["plot_histogram", "run_pairs"]


def run_pairs(
    estimator, pairs: list[dict], base: Path, progress: Callable[[], None] | None = None
) -> list[dict]:
    """Estimate every pair (rows in the pairs-file format); failures become error records.

    The pairs run in :func:`~dvmcli.batch.reference_order` (each reference's features are
    extracted once, as in `dvm batch`); the records come back in input order.
    """
    from dvmcli.batch import reference_order

    out: list[dict | None] = [None] * len(pairs)
    for n, row in reference_order([(str(n), row) for n, row in enumerate(pairs)]):
        i = int(n) + 1
        pid = str(row.get("id", f"line-{i}"))
        try:
            spec = parse_pair(row, base, i)
            res = estimator(
                spec.ref, spec.query, prompt=spec.prompt, K=spec.K, K_ref=spec.K_ref, bbox=spec.bbox,
                ref_bbox=spec.ref_bbox, ref_rotation=spec.ref_rotation, ref_depth=spec.ref_depth, id=spec.id,
            )  # fmt: skip
            out[i - 1] = res.to_dict()
        except Exception as exc:  # a failed pair is scored as a failure, not a crash
            out[i - 1] = {"id": pid, "ref": row.get("ref"), "query": row.get("query"), "error": str(exc)}
        if progress:
            progress()
    return out


def plot_histogram(report: dict, path: Path, title: str = "") -> None:
    """Histogram of rotation errors (method vs identity baseline), like the paper's figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = np.arange(0, 181, 10)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.hist(report["identity_errors_deg"], bins=bins, alpha=0.45, label="identity baseline", color="grey")
    ax.hist(report["errors_deg"], bins=bins, alpha=0.75, label=report.get("name", "method"), color="tab:blue")
    m = report["method"]
    if m["n"]:
        ax.axvline(m["mean_deg"], color="tab:blue", ls="--", lw=1)
    ax.set_xlabel("rotation error (degrees)")
    ax.set_ylabel("pairs")
    ax.set_title(
        title
        or f"mean {m['mean_deg'] or float('nan'):.1f} deg, median {m['median_deg'] or float('nan'):.1f} deg"
    )
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def write_report(report: dict, path: Path) -> None:
    from dvmcli.io.results import atomic_write_text

    atomic_write_text(path, json.dumps(report, indent=1) + "\n")
