"""Run every stage of the matching cascade on every pair, and record what each saw.

    python scripts/probes/cascade_probe.py PAIRS GT -o probe.jsonl [--limit N] [--features xfeat,aliked-n16]

The default estimator (detector, crops) makes the crops; its rotation stage is
replaced by one that runs each extractor of the cascade on every pair up to the
first one the cascade stops at (``CASCADE_STOP``), and records per stage the keypoints,
tentative matches, inliers of each two-view model, the calibrated confidence,
the rotation error against ``GT`` and the time of each step. From these rows
``scripts/probes/choose_cascade_gate.py`` replays any rule that decides from the first
stage whether the second runs, without running the networks again.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from rich.progress import track

from dvmcli.api import Estimator
from dvmcli.geometry import geodesic_angle_deg
from dvmcli.io.pairs import read_pairs
from dvmcli.rotation import RotationEstimate
from dvmcli.rotation.matching import CASCADE_STOP, matching_confidence
from dvmcli.rotation.two_view import solve_rotation


class Recorder:
    """A rotation backend that runs every cascade stage and keeps what each saw."""

    name = "matching"

    def __init__(self, inner) -> None:
        self.inner = inner  # a FeatureMatching
        self.input_size = inner.input_size
        self.weights_name, self.sha256 = inner.weights_name, inner.sha256
        self.rows: list[dict] = []

    def crop_size(self, side_px: float) -> int:
        # The crops the default makes (object-sized); without this the estimator cut every crop
        # at the full input size, which small objects never get.
        return self.inner.crop_size(side_px)

    def __call__(self, ref_crop, query_crop, K_ref, K_query) -> RotationEstimate:
        m = self.inner
        self.rows = []
        for i in range(len(m.stages)):
            ex, mt = m.stage(i)
            t0 = time.perf_counter()
            f0 = ex(ref_crop)
            t1 = time.perf_counter()
            f1 = ex(query_crop)
            t2 = time.perf_counter()
            n_kp = [len(f0), len(f1)]  # extracted; the matcher sees the best m.match_keypoints[i]
            f0, f1 = f0.strongest(m.match_keypoints[i]), f1.strongest(m.match_keypoints[i])
            checked = m.mutual_check(i, f0, f1)  # the matcher's pre-check (not applied here)
            mm = mt(f0, f1)
            t3 = time.perf_counter()
            sol = None
            if len(mm) >= 8:
                p0, p1 = f0.keypoints[mm.idx0], f1.keypoints[mm.idx1]
                sol = solve_rotation(p0, p1, K_ref, K_query, m.solver, m.threshold_px, m.seed)
            t4 = time.perf_counter()
            conf = 0.0 if sol is None else matching_confidence(sol.n_inliers, len(mm))
            self.rows.append({
                "stage": ex.name, "kp": n_kp, "matches": len(mm),
                "mutual": None if checked is None else len(checked[0]),
                "inliers": 0 if sol is None else sol.n_inliers,
                "n_essential": 0 if sol is None else sol.n_essential,
                "n_rotation": 0 if sol is None else sol.n_rotation,
                "model": "none" if sol is None else sol.model, "conf": conf,
                "R": None if sol is None else sol.R.tolist(),
                "ms": {"extract_ref": 1e3 * (t1 - t0), "extract_query": 1e3 * (t2 - t1),
                       "match": 1e3 * (t3 - t2), "solve": 1e3 * (t4 - t3)},
            })  # fmt: skip
            if conf >= CASCADE_STOP:
                break  # no rule runs a later stage after a stage the cascade already stops at
        return RotationEstimate(np.eye(3), 0.0, ())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", type=Path)
    ap.add_argument("gt", type=Path)
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--features", default="xfeat,aliked-n16")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    est = Estimator.from_pretrained(rotation="matching", features=args.features)
    rec = Recorder(est.rotation)
    est.rotation = rec
    gts = {g["id"]: g for g in (json.loads(x) for x in args.gt.read_text().splitlines() if x.strip())}
    rows = [spec for _, spec, _ in read_pairs(args.pairs) if not isinstance(spec, Exception)]
    rows = rows[: args.limit] if args.limit else rows
    with open(args.output, "w") as fh:
        for spec in track(rows, description=args.pairs.parent.name):
            t0 = time.perf_counter()
            res = est(spec.ref, spec.query, prompt=spec.prompt, K=spec.K, K_ref=spec.K_ref,
                      bbox=spec.bbox, ref_bbox=spec.ref_bbox, id=spec.id)  # fmt: skip
            total = 1e3 * (time.perf_counter() - t0)
            g = torch.tensor(gts[spec.id]["R_delta"], dtype=torch.float64)
            for st in rec.rows:
                R = torch.eye(3, dtype=torch.float64) if st["R"] is None else torch.tensor(st["R"])
                st["error_deg"] = float(geodesic_angle_deg(R.double(), g))
                del st["R"]
            side = [1.15 * max(b[2] - b[0], b[3] - b[1]) for b in (res.ref_bbox.xyxy, res.bbox.xyxy)]
            out = {"id": spec.id, "angle_deg": gts[spec.id].get("angle_deg"),
                   "identity_error_deg": float(geodesic_angle_deg(torch.eye(3, dtype=torch.float64), g)),
                   "crop_side_px": side, "detect_ms": res.timings_ms["detect"], "total_ms": total,
                   "stages": rec.rows}  # fmt: skip
            fh.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
