"""WCV alone against WCV with the matcher's lifted matches, on the same pairs.

    python scripts/lifting_ablation.py DATA_DIR [--weights dvmnet-lite-wip] [--features xfeat] [--limit N]

DATA_DIR is a `dvm synth` folder. Every pair runs on its ground-truth boxes
through the fused backend's own path: the matcher on 512 px crops, the
network on the 128 px crops with the tentative matches scaled to them. Per
pair it records the network's rotation alone and with the matches that agree
in 3-D (``DVMNetRotation(..., matches=...)``), and prints mean errors by true
angle beside the identity, over the pairs where the matches changed the
answer and over all pairs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from rich.progress import track

from dvmcli.api import Estimator
from dvmcli.config import EstimatorConfig
from dvmcli.geometry import geodesic_angle_deg
from dvmcli.rotation import RotationEstimate
from dvmcli.rotation.fused import FusedRotation, FusionConfig

BINS = ((0, 30), (30, 60), (60, 90), (90, 120), (120, 181))


class _Both(FusedRotation):
    """The fused path, keeping the network's answer with and without the matches."""

    def __call__(self, ref_crop, query_crop, K_ref, K_query) -> RotationEstimate:
        _, pts = self.matcher.estimate(ref_crop, query_crop, K_ref, K_query)
        self.alone = self._network(ref_crop, query_crop, K_ref, K_query)
        self.lifted = self._network(ref_crop, query_crop, K_ref, K_query, pts)
        return self.lifted


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--features", default="xfeat")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    be = _Both(weights=args.weights, features=args.features, fusion=FusionConfig(fallback="matches"))
    est = Estimator(EstimatorConfig(), be)
    rows = [json.loads(x) for x in (args.data / "pairs.jsonl").read_text().splitlines() if x.strip()]
    gts = {
        g["id"]: g for g in (json.loads(x) for x in (args.data / "gt.jsonl").read_text().splitlines() if x)
    }
    recs = []
    for r in track(rows[: args.limit], description="pairs"):
        est(args.data / r["ref"], args.data / r["query"], K=r.get("K"), K_ref=r.get("K_ref"),
            bbox=r.get("bbox"), ref_bbox=r.get("ref_bbox"))  # fmt: skip
        g = torch.tensor(gts[r["id"]]["R_delta"], dtype=torch.float64)

        def err(R, g=g):
            return float(geodesic_angle_deg(torch.as_tensor(np.asarray(R), dtype=torch.float64), g))

        used = be.lifted.source == "dvmnet+matches"
        recs.append({"id": r["id"], "angle": err(np.eye(3)), "alone": err(be.alone.delta_R),
                     "lifted": err(be.lifted.delta_R), "used": used})  # fmt: skip
    angle = np.array([x["angle"] for x in recs])
    used = np.array([x["used"] for x in recs])
    report = {}
    for subset, keep in (("matches used", used), ("all pairs", np.ones_like(used))):
        rep = {"pairs": int(keep.sum())}
        for key in ("alone", "lifted"):
            e = np.array([x[key] for x in recs])
            rep[key] = {"mean_deg": round(float(e[keep].mean()), 1)}
            for lo, hi in BINS:
                k = keep & (angle >= lo) & (angle < hi)
                if k.any():
                    rep[key][f"{lo}-{min(hi, 180)}"] = round(float(e[k].mean()), 1)
        rep["identity"] = {"mean_deg": round(float(angle[keep].mean()), 1)}
        for lo, hi in BINS:
            k = keep & (angle >= lo) & (angle < hi)
            if k.any():
                rep["identity"][f"{lo}-{min(hi, 180)}"] = round(float(angle[k].mean()), 1)
        report[subset] = rep
    text = json.dumps(report, indent=1)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
