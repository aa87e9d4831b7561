"""How much of LightGlue's work on the cascade's second stage can go: its point pruning
(``width_confidence``) and early stop (``depth_confidence``), measured, then replayed.

    python scripts/probes/lightglue_pruning_probe.py probe PAIRS GT -o rows.jsonl [--limit N] [--threads 1]
    python scripts/probes/lightglue_pruning_probe.py replay rows_a.jsonl ...

``probe`` makes each pair's crops as the default does (its boxes, else the whole
images) and runs the default's first stage (XFeat + LighterGlue). Where the gate lets
the second stage run, it extracts ALIKED-N16 once and runs LightGlue (after the
default's mutual-neighbour check) under each setting of :data:`VARIANTS`, recording its
confidence, its answer's error against ``GT`` and the milliseconds of matching and
solving. ``replay`` gives, per set and setting, the fused default's mean error (the
cascade's pick, the identity below ``FusionConfig.matcher_confidence``), how many pairs
changed against the current setting, and LightGlue's mean milliseconds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from rich.progress import track

# name -> (width_confidence, depth_confidence); the first is the setting the default runs.
VARIANTS = {
    "w0.99 d0.95": (0.99, 0.95),
    "w0.95 d0.95": (0.95, 0.95),
    "w0.9 d0.95": (0.9, 0.95),
    "w0.99 d0.9": (0.99, 0.9),
    "w0.95 d0.9": (0.95, 0.9),
}


def probe(args: argparse.Namespace) -> None:
    from dvmcli.api import Estimator
    from dvmcli.geometry import geodesic_angle_deg
    from dvmcli.io.images import load_image
    from dvmcli.io.pairs import read_pairs
    from dvmcli.rotation.matching import second_stage_can_help

    torch.set_num_threads(args.threads)
    est = Estimator.from_pretrained()
    m = est.rotation.matcher
    gts = {g["id"]: g for g in (json.loads(x) for x in args.gt.read_text().splitlines() if x.strip())}
    specs = [s for _, s, _ in read_pairs(args.pairs) if not isinstance(s, Exception)][: args.limit]
    eye = torch.eye(3, dtype=torch.float64)

    def err(sol, R_gt) -> float:
        R = eye if sol is None else torch.tensor(sol.R, dtype=torch.float64)
        return float(geodesic_angle_deg(R, R_gt))

    with open(args.output, "w") as fh:
        for spec in track(specs, description=args.pairs.parent.name):
            ref, query = load_image(spec.ref), load_image(spec.query)
            rbox = spec.ref_bbox or (0, 0, ref.shape[1], ref.shape[0])
            qbox = spec.bbox or (0, 0, query.shape[1], query.shape[0])
            K = np.asarray(spec.K)
            K_ref = np.asarray(spec.K_ref) if spec.K_ref is not None else K
            (rc, rp), (qc, qp) = est.crop(ref, rbox), est.crop(query, qbox)
            Kr, Kq = rp.crop_K(K_ref), qp.crop_K(K)
            R_gt = torch.tensor(gts[spec.id]["R_delta"], dtype=torch.float64)
            sol, conf, stats, _, _ = m._stage(0, rc, qc, Kr, Kq)
            share = min(rc.shape[0], qc.shape[0]) / m.input_size
            row = {"id": spec.id, "identity_error_deg": err(None, R_gt),
                   "first": {"conf": conf, "error_deg": err(sol, R_gt)}, "second": {}}  # fmt: skip
            if second_stage_can_help(stats, conf, m.max_keypoints, share, m.gate):
                ex, lg = m.stage(1)
                t0 = time.perf_counter()
                m._extract(ex, rc), m._extract(ex, qc)  # cached for every variant below
                row["aliked_ms"] = 1e3 * (time.perf_counter() - t0)
                for name, (width, depth) in VARIANTS.items():
                    lg._width_confidence = lg.model.conf.width_confidence = width
                    lg.model.conf.depth_confidence = depth
                    t0 = time.perf_counter()
                    sol1, conf1, stats1, _, _ = m._stage(1, rc, qc, Kr, Kq)
                    ms = 1e3 * (time.perf_counter() - t0)
                    row["second"][name] = {
                        "conf": conf1, "error_deg": err(sol1, R_gt), "matches": stats1.matches,
                        "model": stats1.model, "ms": ms,
                    }  # fmt: skip
                width, depth = next(iter(VARIANTS.values()))
                lg._width_confidence = lg.model.conf.width_confidence = width
                lg.model.conf.depth_confidence = depth
            fh.write(json.dumps(row) + "\n")


def _answer(row: dict, variant: str | None, threshold: float) -> float:
    """The fused default's error on ``row`` with the second stage under ``variant``."""
    pick = row["first"]
    if row["second"]:
        b = row["second"][variant]
        pick = b if b["conf"] > pick["conf"] else pick
    return pick["error_deg"] if pick["conf"] >= threshold else row["identity_error_deg"]


def replay(args: argparse.Namespace) -> None:
    from dvmcli.rotation.fused import FusionConfig

    threshold = FusionConfig().matcher_confidence
    base = next(iter(VARIANTS))
    print("set (pairs, second-stage runs) | setting: mean error, pairs changed, LightGlue + solver mean ms")
    for p in args.rows:
        rows = [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
        ran = [r for r in rows if r["second"]]
        cells = []
        for v in VARIANTS:
            e = np.array([_answer(r, v, threshold) for r in rows])
            e0 = np.array([_answer(r, base, threshold) for r in rows])
            ms = np.mean([r["second"][v]["ms"] for r in ran]) if ran else 0.0
            cells.append(f"{v}: {e.mean():.2f}, {int(np.sum(np.abs(e - e0) > 1e-6))}, {ms:.0f}")
        print(f"{p.stem} ({len(rows)}, {len(ran)}) | " + " | ".join(cells))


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
    args = ap.parse_args()
    probe(args) if args.cmd == "probe" else replay(args)


if __name__ == "__main__":
    main()
