"""Fit the `matching` backend's confidence on synth validation pairs (logistic regression).

    python scripts/probes/calibrate_matching.py VAL_DIR [VAL_DIR ...] [--features xfeat] [-o fit.json]

Each VAL_DIR is a `dvm synth` folder of train-split objects (never the test
split). For every pair it runs the backend on ground-truth boxes, records the
inlier count and share, and fits P(error < 15 deg) = sigmoid(a log(1 + inliers)
+ b share + c). It prints the fit and, per confidence threshold, how many pairs
pass and how many of those are right: the numbers behind
``dvmcli.rotation.matching.CONFIDENCE_FIT`` and ``FusionConfig.matcher_confidence``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from rich.progress import track
from scipy.optimize import minimize

from dvmcli.api import Estimator
from dvmcli.config import EstimatorConfig
from dvmcli.geometry import geodesic_angle_deg
from dvmcli.rotation.matching import FeatureMatching


def collect(folder: Path, backend: FeatureMatching) -> list[dict]:
    est = Estimator(EstimatorConfig(rotation="matching"), backend)
    rows = [json.loads(x) for x in (folder / "pairs.jsonl").read_text().splitlines() if x.strip()]
    gts = {g["id"]: g for g in (json.loads(x) for x in (folder / "gt.jsonl").read_text().splitlines() if x)}
    out = []
    for r in track(rows, description=f"matching {folder.name}"):
        res = est(folder / r["ref"], folder / r["query"], K=r.get("K"), K_ref=r.get("K_ref"),
                  bbox=r.get("bbox"), ref_bbox=r.get("ref_bbox"))  # fmt: skip
        g = torch.tensor(gts[r["id"]]["R_delta"], dtype=torch.float64)
        st = backend.last_stats
        out.append({"error_deg": float(geodesic_angle_deg(torch.as_tensor(res.delta_R), g)),
                    "inliers": st.inliers, "matches": st.matches})  # fmt: skip
    return out


def fit(recs: list[dict]) -> dict:
    inl = np.array([r["inliers"] for r in recs], float)
    share = np.array([r["inliers"] / r["matches"] if r["matches"] else 0.0 for r in recs])
    ok = np.array([r["error_deg"] < 15 for r in recs], float)
    X = np.stack([np.log1p(inl), share, np.ones_like(inl)], 1)
    m = inl > 0  # no inliers: confidence 0 by definition

    def nll(w):
        p = np.clip(1 / (1 + np.exp(-(X[m] @ w))), 1e-9, 1 - 1e-9)
        return -(ok[m] * np.log(p) + (1 - ok[m]) * np.log(1 - p)).sum() + 0.01 * (w[:2] ** 2).sum()

    w = minimize(nll, np.array([1.0, 1.0, -5.0]), method="L-BFGS-B").x
    conf = np.where(m, 1 / (1 + np.exp(-(X @ w))), 0.0)
    table = []
    for t in (0.2, 0.3, 0.4, 0.5, 0.6, 0.7):
        s = conf >= t
        table.append({"threshold": t, "pairs": int(s.sum()), "right": int(ok[s].sum())})
    return {"a": round(float(w[0]), 2), "b": round(float(w[1]), 2), "c": round(float(w[2]), 2),
            "pairs": len(recs), "right": int(ok.sum()), "thresholds": table}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--features", default="xfeat")
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args()
    backend = FeatureMatching(features=args.features)
    recs = [r for f in args.folders for r in collect(f, backend)]
    res = fit(recs)
    text = json.dumps(res, indent=2)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
    assert all(math.isfinite(res[k]) for k in "abc")


if __name__ == "__main__":
    main()
