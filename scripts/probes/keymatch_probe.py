"""Replay the lite detector's keypoint check on saved candidates: which fusion finds the most targets.

    dvm eval --pairs SET/pairs.jsonl --gt SET/gt.jsonl --no-boxes --features xfeat -o r.json \\
        --save-results cands.jsonl        # run with LiteConfig.match_check = 0, so the candidates are the
                                          # ones the check would see, in the order before it
    python scripts/probes/keymatch_probe.py cands.jsonl SET/gt.jsonl [--limit N] [--save counts.json]

For every pair, each of ``bbox.proposals`` (the ten candidates) and the reference box are cut out
as :mod:`dvmcli.detect.keymatch` does, their XFeat matches counted (those one affine map
explains, :func:`~dvmcli.detect.keymatch.match_counts`), and the candidates re-ranked by each
fusion rule (the keypoint count alone: no outlines, no calibration); prints the hit rate of the
top box (IoU >= 0.5) for each.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dvmcli.detect.keymatch import MatchFusion, box_features, fuse_matches, match_counts
from dvmcli.detect.refine import logit
from dvmcli.eval.metrics import box_iou
from dvmcli.features import get_extractor
from dvmcli.io.images import load_image

RULES = {
    "none (before)": lambda p, n: logit(p),
    "matches / 10, w = 1": lambda p, n: logit(p) + n / 10,
    "matches / 10, w = 1.5": lambda p, n: logit(p) + 1.5 * n / 10,
    "matches / 10, w = 2": lambda p, n: logit(p) + 2 * n / 10,
    "log(1 + matches), w = 1.5": lambda p, n: logit(p) + 1.5 * np.log1p(n),
    "beyond the median, w = 1.5 (default)": lambda p, n: fuse_matches(p, n),
    "beyond 2x median, w = 1.5": lambda p, n: fuse_matches(p, n, MatchFusion(median_factor=2.0)),
    "beyond 2x median, w = 2": lambda p, n: fuse_matches(p, n, MatchFusion(weight=2.0, median_factor=2.0)),
    "beyond 3x median, w = 2": lambda p, n: fuse_matches(p, n, MatchFusion(weight=2.0, median_factor=3.0)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, help="dvm eval --save-results JSONL (with bbox.proposals)")
    ap.add_argument("gt", type=Path, help="ground truth JSONL with bbox")
    ap.add_argument("--limit", type=int, default=None, help="the first this many pairs")
    ap.add_argument("--save", type=Path, default=None, help="write per-candidate scores, counts, IoUs here")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gt = {}
    for line in args.gt.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            gt[row["id"]] = row["bbox"]
    rows = [json.loads(x) for x in args.results.read_text().splitlines() if x.strip()][: args.limit]
    ex = get_extractor("xfeat")
    table = []
    for r in rows:
        props = r["bbox"].get("proposals") or []
        if not props or r["id"] not in gt or r.get("ref_bbox") is None:
            continue
        ref = load_image(r["ref"])
        query = load_image(r["query"])
        ref_feat = box_features(ex, ref, np.asarray([r["ref_bbox"]["xyxy"]]))[0]
        boxes = np.asarray([p["xyxy"] for p in props], np.float64)
        counts = match_counts(ex, ref_feat, query, boxes)
        table.append(
            {
                "id": r["id"],
                "score": [float(p["score"]) for p in props],
                "matches": counts.tolist(),
                "iou": [box_iou(b, gt[r["id"]]) for b in boxes],
            }
        )
    if args.save:
        args.save.write_text(json.dumps(table))
    print(f"{len(table)} pairs with candidates")
    for name, rule in RULES.items():
        hits = []
        for t in table:
            z = rule(np.asarray(t["score"]), np.asarray(t["matches"], np.float64))
            hits.append(t["iou"][int(np.argmax(z))] >= 0.5)
        print(f"{name:40s} hit rate {np.mean(hits):.3f}")


if __name__ == "__main__":
    main()
