"""Choose the fused default's matcher threshold on synth validation pairs.

    python scripts/probes/choose_matcher_threshold.py VAL_DIR [VAL_DIR ...] [--features A,B] [-o out.json]

Each VAL_DIR is a `dvm synth` folder of train-split objects (never the test
split). Every extractor of the cascade runs on every pair (ground-truth
boxes), so the cascade's answer for any threshold is known (``cascade_pick``,
the backend's own rule: the first stage at ``CASCADE_STOP``, else the most
confident).
For each threshold the fused default answers that rotation where its
confidence reaches the threshold and the identity elsewhere. The script
prints mean error and the per-bin means beside the identity. Among the
thresholds never worse than the identity in the 0-30 and 30-60 deg bins it
picks the largest whose mean is within ``TIE_DEG`` of the lowest: at equal
error, answering fewer pairs is the safer side on data unlike the renders.
That is the number behind ``FusionConfig.matcher_confidence``.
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
from dvmcli.rotation.matching import DEFAULT_FEATURES, FeatureMatching, cascade_pick

BINS = ((0, 30), (30, 60), (60, 90), (90, 120), (120, 181))
TIE_DEG = 0.1  # means closer than this count as equal
THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6)


def collect(folders: list[Path], names: list[str]) -> list[dict]:
    """Per pair: the true angle and, per extractor, (confidence, error)."""
    ests = [Estimator(EstimatorConfig(rotation="matching"), FeatureMatching(features=n)) for n in names]
    out = []
    for folder in folders:
        rows = [json.loads(x) for x in (folder / "pairs.jsonl").read_text().splitlines() if x.strip()]
        lines = (folder / "gt.jsonl").read_text().splitlines()
        gts = {g["id"]: g for g in (json.loads(x) for x in lines if x.strip())}
        for r in track(rows, description=f"matching {folder.name}"):
            g = torch.tensor(gts[r["id"]]["R_delta"], dtype=torch.float64)
            rec = {"angle": float(geodesic_angle_deg(torch.eye(3, dtype=torch.float64), g)), "stages": []}
            for est in ests:
                res = est(folder / r["ref"], folder / r["query"], K=r.get("K"), K_ref=r.get("K_ref"),
                          bbox=r.get("bbox"), ref_bbox=r.get("ref_bbox"))  # fmt: skip
                err = float(geodesic_angle_deg(torch.as_tensor(res.delta_R), g))
                rec["stages"].append((float(res.confidence), err))
            out.append(rec)
    return out


def table(recs: list[dict]) -> list[dict]:
    angle = np.array([r["angle"] for r in recs])
    cc = np.array([cascade_pick(r["stages"], lambda st: st[0]) for r in recs])  # (confidence, error)
    rows = []
    for t in THRESHOLDS:
        err = np.where(cc[:, 0] >= t, cc[:, 1], angle)
        bins = {}
        for lo, hi in BINS:
            k = (angle >= lo) & (angle < hi)
            if k.any():
                # (this threshold's mean, the identity's mean) in the bin
                pair = (round(float(err[k].mean()), 1), round(float(angle[k].mean()), 1))
                bins[f"{lo}-{min(hi, 180)}"] = pair
        near_ok = all(bins[b][0] <= bins[b][1] for b in ("0-30", "30-60") if b in bins)
        answered = int((cc[:, 0] >= t).sum())
        rows.append({"threshold": t, "mean_deg": round(float(err.mean()), 2), "answered": answered,
                     "bins": bins, "near_not_worse": near_ok})  # fmt: skip
    return rows


def choose(rows: list[dict]) -> float | None:
    """The largest near-safe threshold whose mean is within TIE_DEG of the best near-safe one."""
    ok = [r for r in rows if r["near_not_worse"]]
    if not ok:
        return None
    best = min(r["mean_deg"] for r in ok)
    return max(r["threshold"] for r in ok if r["mean_deg"] <= best + TIE_DEG)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--features", default=DEFAULT_FEATURES)
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args()
    names = [n.strip() for n in args.features.split(",") if n.strip()]
    recs = collect(args.folders, names)
    rows = table(recs)
    chosen = choose(rows)
    identity = round(float(np.mean([r["angle"] for r in recs])), 2)
    res = {"features": args.features, "pairs": len(recs), "identity_mean_deg": identity,
           "thresholds": rows, "chosen": chosen}  # fmt: skip
    text = json.dumps(res, indent=1)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
        args.output.with_suffix(".pairs.json").write_text(json.dumps(recs) + "\n")


if __name__ == "__main__":
    main()
