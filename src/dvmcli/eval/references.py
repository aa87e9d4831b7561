"""How the query-rotation error falls with the number of references.

From a `dvm synth` folder (``views.jsonl``: every view's image, box and
object-to-camera rotation ``R``), each trial takes one query view and five
other views of the same object as references with known rotations. For
``k = 1..max_refs`` the query rotation ``R_q`` (object -> query camera) is
estimated from the first ``k`` references (:meth:`Estimator.estimate_multi`)
and compared with the truth; the sets are nested, so the only change from one
``k`` to the next is one more reference.

Baseline beside it: ``R_q = R_r`` (the identity relative rotation), averaged
over the same references the same way, i.e. "the query looks like the average
reference".
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dvmcli.errors import InputError
from dvmcli.eval.metrics import summarise
from dvmcli.geometry import average_rotations_6d, geodesic_angle_deg

__all__ = ["reference_trials", "run_references"]


def reference_trials(folder: str | Path, n_queries: int = 50, max_refs: int = 5, seed: int = 0) -> list[dict]:
    """Trials ``{"query": view, "refs": [view, ...]}`` (views as ``views.jsonl`` rows
    with absolute paths); objects with fewer than ``max_refs + 1`` views are skipped."""
    folder = Path(folder)
    path = folder / "views.jsonl"
    if not path.is_file():
        raise InputError(f"{folder}: no views.jsonl (a `dvm synth` folder is needed)")
    by_obj: dict[str, list[dict]] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            r["image"] = str(folder / r["image"])
            by_obj.setdefault(r["object"], []).append(r)
    objs = sorted(o for o, v in by_obj.items() if len(v) > max_refs)
    if not objs:
        raise InputError(f"{path}: no object has more than {max_refs} views")
    rng = np.random.default_rng(seed)
    trials = []
    for _ in range(n_queries):
        views = by_obj[objs[int(rng.integers(len(objs)))]]
        pick = rng.choice(len(views), max_refs + 1, replace=False)
        trials.append({"query": views[int(pick[0])], "refs": [views[int(i)] for i in pick[1:]]})
    return trials


def run_references(
    est, trials: list[dict], max_refs: int = 5, advance: Callable[[], None] | None = None
) -> dict:
    """Errors (degrees) of ``R_q`` per number of references, method and baseline.

    Returns ``{"max_refs", "trials", "by_references": [{"k", "method": {...},
    "baseline": {...}}, ...], "failures"}``; a trial that raises counts as a
    failure for every ``k`` and is left out of the means.
    """
    from dvmcli.api import Reference

    method: dict[int, list[float]] = {k: [] for k in range(1, max_refs + 1)}
    base: dict[int, list[float]] = {k: [] for k in range(1, max_refs + 1)}
    failures = []
    for t in trials:
        q = t["query"]
        Rq = torch.as_tensor(np.asarray(q["R"], dtype=np.float64))[None]
        refs = [
            Reference(r["image"], np.asarray(r["R"], dtype=np.float64), r["bbox"], r["K"]) for r in t["refs"]
        ]
        m_k, b_k = [], []
        try:
            for k in range(1, max_refs + 1):
                res = est.estimate_multi(
                    refs[:k], q["image"], K=q["K"], bbox=q["bbox"], id=f"{q['object']}-{k}"
                )
                R = torch.as_tensor(np.asarray(res.query_rotation, dtype=np.float64))[None]
                m_k.append(float(geodesic_angle_deg(R, Rq)[0]))
                Rr = torch.as_tensor(np.stack([r.rotation for r in refs[:k]]))
                Rb = average_rotations_6d(Rr, torch.ones(k, dtype=torch.float64))[None]
                b_k.append(float(geodesic_angle_deg(Rb, Rq)[0]))
        except InputError as exc:  # counted, and left out for every k alike
            failures.append(f"{q['image']}: {exc}")
        else:
            for k in range(1, max_refs + 1):
                method[k].append(m_k[k - 1])
                base[k].append(b_k[k - 1])
        if advance:
            advance()
    return {
        "max_refs": max_refs,
        "trials": len(trials),
        "by_references": [
            {"k": k, "method": summarise(method[k]), "baseline": summarise(base[k])}
            for k in range(1, max_refs + 1)
        ],
        "failures": failures,
    }
