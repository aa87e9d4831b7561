"""How many keypoints each cascade stage matches, and at which crop side: measured, then replayed.

    python scripts/probes/keypoint_budget_probe.py probe PAIRS GT -o rows.jsonl [--limit N] [--threads 1]
    python scripts/probes/keypoint_budget_probe.py replay rows_a.jsonl ... [--stop 0.5 0.4 0.3]
        [--second 512_1024]

``probe`` makes each pair's crops as the default does (its boxes, else the whole
images), extracts 1,024 keypoints per crop at the crop's side and at 384 px, and
matches the best-scored 1,024, 768 or 512 of them (XFeat + LighterGlue: the
cascade's first stage). Where the cascade's gate would let the second stage run
(full-size crops whose first extraction filled its budget, a variant under 0.5
confident), it does the same for ALIKED-N16 + LightGlue. Per variant it records
the points, matches, inliers, the calibrated confidence, the rotation error
against ``GT`` and the milliseconds of extraction, matching and solving.

``replay`` reads those rows and, for each first-stage variant and cascade stop,
replays the fused default (the first stage; the second where the first is under
the stop and the gate lets it; the matcher's answer where at least
``FusionConfig.matcher_confidence`` confident, else the identity; ``--second``
picks the second stage's variant): mean error,
median and mean milliseconds of the rotation stage, and how many pairs ran the
second stage.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from rich.progress import track

SIDES = (512, 384)  # crop sides tried (a crop is only ever shrunk to them)
FIRST_BUDGETS = {512: (1024, 768, 512), 384: (1024, 512)}  # XFeat points matched per crop, by side
SECOND_BUDGETS = (1024, 512)  # ALIKED points matched per crop


def _clock(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, 1e3 * (time.perf_counter() - t0)


def _shrink(crop: np.ndarray, K: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """``crop`` resized to ``side`` where it is larger, and its intrinsics scaled with it (corner origin)."""
    if crop.shape[0] <= side:
        return crop, K
    s = side / crop.shape[0]
    return cv2.resize(crop, (side, side), interpolation=cv2.INTER_AREA), np.diag([s, s, 1.0]) @ K


def probe(args: argparse.Namespace) -> None:
    from dvmcli.api import Estimator
    from dvmcli.geometry import geodesic_angle_deg
    from dvmcli.io.images import load_image
    from dvmcli.io.pairs import read_pairs
    from dvmcli.rotation.matching import MatchStats, matching_confidence, second_stage_can_help
    from dvmcli.rotation.two_view import solve_rotation

    torch.set_num_threads(args.threads)
    est = Estimator.from_pretrained()
    m = est.rotation.matcher
    gts = {g["id"]: g for g in (json.loads(x) for x in args.gt.read_text().splitlines() if x.strip())}
    specs = [s for _, s, _ in read_pairs(args.pairs) if not isinstance(s, Exception)][: args.limit]
    eye = torch.eye(3, dtype=torch.float64)

    def variants(stage, crops, side, budgets, R_gt):
        ex, mt = m.stage(stage)
        (a0, K0), (a1, K1) = (_shrink(c, K, side) for c, K in crops)
        (f0, t0), (f1, t1) = _clock(ex, a0), _clock(ex, a1)
        out = {}
        for k in budgets:
            g0, g1 = f0.strongest(k), f1.strongest(k)
            mm, tm = _clock(mt, g0, g1)
            sol, ts = None, 0.0
            if len(mm) >= 8:
                p0, p1 = g0.keypoints[mm.idx0], g1.keypoints[mm.idx1]
                sol, ts = _clock(solve_rotation, p0, p1, K0, K1, m.solver, m.threshold_px, m.seed)
            if sol is not None and not np.all(np.isfinite(sol.R)):
                sol = None
            R = eye if sol is None else torch.tensor(sol.R, dtype=torch.float64)
            out[f"{side}_{k}"] = {
                "kp": [len(f0), len(f1)], "matches": len(mm), "inliers": 0 if sol is None else sol.n_inliers,
                "conf": 0.0 if sol is None else matching_confidence(sol.n_inliers, len(mm)),
                "error_deg": float(geodesic_angle_deg(R, R_gt)),
                "ms": {"extract": t0 + t1, "match": tm, "solve": ts},
            }  # fmt: skip
        return out

    with open(args.output, "w") as fh:
        for spec in track(specs, description=args.pairs.parent.name):
            ref, query = load_image(spec.ref), load_image(spec.query)
            rbox = spec.ref_bbox or (0, 0, ref.shape[1], ref.shape[0])
            qbox = spec.bbox or (0, 0, query.shape[1], query.shape[0])
            K = np.asarray(spec.K)
            K_ref = np.asarray(spec.K_ref) if spec.K_ref is not None else K
            (rc, rp), (qc, qp) = est.crop(ref, rbox), est.crop(query, qbox)
            crops = ((rc, rp.crop_K(K_ref)), (qc, qp.crop_K(K)))
            R_gt = torch.tensor(gts[spec.id]["R_delta"], dtype=torch.float64)
            first = {}
            for side in SIDES:
                first.update(variants(0, crops, side, FIRST_BUDGETS[side], R_gt))
            share = min(rc.shape[0], qc.shape[0]) / m.input_size
            # The gate's texture and size rules on the full extraction (confidence 0: the stop is
            # replayed later, up to 0.5).
            kp = tuple(first[f"{SIDES[0]}_{m.max_keypoints}"]["kp"])
            gate_open = second_stage_can_help(
                MatchStats(kp, 0, 0, "none"), 0.0, m.max_keypoints, share, m.gate
            )
            second = {}
            if gate_open and min(v["conf"] for v in first.values()) < 0.5:
                for side in SIDES:
                    second.update(variants(1, crops, side, SECOND_BUDGETS, R_gt))
            row = {"id": spec.id, "identity_error_deg": float(geodesic_angle_deg(eye, R_gt)),
                   "crop_px": [rc.shape[0], qc.shape[0]], "first": first, "second": second}  # fmt: skip
            fh.write(json.dumps(row) + "\n")


def _replay_pair(row: dict, first: str, second: str, stop: float, threshold: float):
    """``(error_deg, ms, ran)``: the fused default's error, its rotation stage's milliseconds and
    whether the second stage ran."""
    a = row["first"][first]
    ms, pick, ran = sum(a["ms"].values()), a, False
    if a["conf"] < stop and row["second"]:
        b, ran = row["second"][second], True
        ms += sum(b["ms"].values())
        pick = b if b["conf"] > a["conf"] else a
    return (pick["error_deg"] if pick["conf"] >= threshold else row["identity_error_deg"]), ms, ran


def replay(args: argparse.Namespace) -> None:
    from dvmcli.rotation.fused import FusionConfig

    threshold = FusionConfig().matcher_confidence
    sets = {p.stem: [json.loads(x) for x in p.read_text().splitlines() if x.strip()] for p in args.rows}
    second = args.second
    head = " | ".join(f"{s}: mean error, median / mean ms, second runs" for s in sets)
    print(f"first stage (side_points), stop | {head}")
    for first in (f"{s}_{k}" for s in SIDES for k in FIRST_BUDGETS[s]):
        for stop in args.stop:
            cells = []
            for rows in sets.values():
                err, ms, ran = zip(
                    *(_replay_pair(r, first, second, stop, threshold) for r in rows), strict=True
                )
                cells.append(f"{np.mean(err):.2f}, {np.median(ms):.0f} / {np.mean(ms):.0f}, {sum(ran)}")
            print(f"{first}, {stop} | " + " | ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("probe")
    p.add_argument("pairs", type=Path)
    p.add_argument("gt", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    r = sub.add_parser("replay")
    r.add_argument("rows", nargs="+", type=Path)
    r.add_argument("--stop", nargs="+", type=float, default=[0.5, 0.4, 0.3])
    r.add_argument(
        "--second", default=f"{SIDES[0]}_{SECOND_BUDGETS[0]}", help="second-stage variant, SIDE_POINTS"
    )
    args = ap.parse_args()
    probe(args) if args.cmd == "probe" else replay(args)


if __name__ == "__main__":
    main()
