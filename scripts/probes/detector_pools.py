"""Record every candidate the lite detector weighs per query, then replay its last two stages under
other rules, without running the networks again.

    python scripts/probes/detector_pools.py record SET/pairs.jsonl SET/gt.jsonl pool.jsonl [--limit N]
    python scripts/probes/detector_pools.py replay pool.jsonl [pool2.jsonl ...]

``record`` runs the first stage on each query (its reference box given, the query box not), then
refines *every* proposal (the second stage's head, its on-target probability and the verifier's
cosine), and cuts out the best 20 refined boxes by the first stage's order (``--checked``) for the
last look: their mutual XFeat matches to the reference box and those one affine map explains, at
several cosine floors and inlier distances. Also the outline cosine of every box, as proposed and
as refined, and every box's IoU with the true box; one JSON line a query.

``replay`` re-runs the second stage and the last look on those records as
:class:`~dvmcli.detect.lite.LiteDetector` does (its fusion, :func:`~dvmcli.detect.keymatch.fuse_matches`,
:func:`~dvmcli.detect.keymatch.calibrate`) under the rules of ``RULES`` and prints, per file, the
top box's hit rate (IoU >= 0.5), recall@10 and the share of misses and of hits whose calibrated
score is below 0.5. The default rule reproduces the detector's choice up to the check's shared
crops (a candidate overlapping another at IoU > 0.7 shares its count there).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from dvmcli.detect import get_detector
from dvmcli.detect.keymatch import (
    MATCH_FUSION,
    affine_inliers,
    box_features,
    calibrate,
    fuse_matches,
    shape_descriptor,
    shape_similarities,
)
from dvmcli.detect.refine import fuse, logit, refine
from dvmcli.detect.verify import verify_similarity
from dvmcli.eval.metrics import box_iou
from dvmcli.features.matchers import MutualNearestNeighbour
from dvmcli.io.images import load_image
from dvmcli.io.pairs import read_pairs

CHECKED = 20  # refined boxes whose matches are recorded (the detector refines 20 and checks 14)
FLOORS = (0.6, 0.7, 0.8)  # cosine floors of the mutual matches recorded
INLIER_PX = (4.0, 8.0, 12.0)  # RANSAC inlier distances recorded, px of the 256 px crops


def record(args) -> None:
    torch.set_num_threads(args.threads)
    gt = {}
    for line in args.gt.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            gt[row["id"]] = row
    det = get_detector("lite")
    with args.out.open("w") as out:
        for n, (_, spec, _) in enumerate(read_pairs(args.pairs)):
            if args.limit and n >= args.limit:
                break
            if isinstance(spec, Exception) or spec.id not in gt or spec.ref_bbox is None:
                continue
            query, ref_img = load_image(spec.query), load_image(spec.ref)
            truth = gt[spec.id]["bbox"]
            boxes, feats, _ = det.proposals(query, spec.prompt, ref_img, spec.ref_bbox)
            if not len(boxes):
                continue
            p1 = det.rank(feats, det.config.ranking)
            ref = det.reference_features(ref_img, spec.ref_bbox)
            refined, p_on = refine(det, det.refiner, query, boxes, ref, det.config.second_stage_passes)
            sim = verify_similarity(det.verifier, ref_img, spec.ref_bbox, query, refined)
            top = np.argsort(-p1, kind="stable")[: args.checked or None]
            top = top[(refined[top, 2] > refined[top, 0]) & (refined[top, 3] > refined[top, 1])]
            ref_kp = box_features(det.extractor, ref_img, np.asarray([ref.box]))[0]
            matches = {}
            for i, f in zip(top, box_features(det.extractor, query, refined[top]), strict=True):
                row = {}
                for floor in FLOORS:
                    m = MutualNearestNeighbour(ratio=1.0, min_similarity=floor)(ref_kp, f)
                    a, b = ref_kp.keypoints[m.idx0], f.keypoints[m.idx1]
                    row[f"mutual@{floor}"] = len(m)
                    for px in INLIER_PX:
                        row[f"affine@{floor}/{px}"] = affine_inliers(a, b, px)
                matches[int(i)] = row
            ref_shape = shape_descriptor(ref_img, ref.box)
            shape = shape_similarities(ref_shape, query, refined)
            rec = {
                "id": spec.id, "p1": p1.tolist(), "p_on": p_on.tolist(),
                "sim": None if sim is None else np.asarray(sim).tolist(), "shape": shape.tolist(),
                "shape_proposed": shape_similarities(ref_shape, query, boxes).tolist(),
                "iou": [box_iou(b, truth) for b in boxes],
                "iou_refined": [box_iou(b, truth) for b in refined],
                "matches": {str(k): v for k, v in matches.items()},
                "occlusion": gt[spec.id].get("occlusion"),
            }  # fmt: skip
            out.write(json.dumps(rec) + "\n")
            if n % 20 == 0:
                print(f"{n} queries", flush=True)


@dataclass(frozen=True)
class Rule:
    """One way to run the second stage and the last look on a record."""

    count: str = "affine@0.8/8.0"  # which recorded count the check weighs
    overrides: tuple[tuple[str, float], ...] = ()  # MatchFusion fields changed
    refined: int = 20  # proposals refined (LiteConfig.second_stage); needs that many recorded
    checked: int = 14  # candidates checked (LiteConfig.match_check)
    # Logits per unit of a proposal's outline cosine beyond the pool's median, added to the first
    # stage's score to choose the ones refined (0: the first stage's order).
    pre_outline: float = 0.0
    # Only the first stage's best this many have their outline read for that (0: every proposal);
    # the rest keep their score, as if their outline were the median.
    pre_window: int = 0


RULES = {
    "all mutual matches beyond 2x median": Rule("mutual@0.8", (("median_factor", 2.0),)),
    "affine inliers beyond the median (default)": Rule(),
    "the same, 3 logits per 10": Rule(overrides=(("weight", 3.0),)),
    "the same, floor 0.6": Rule("affine@0.6/8.0"),
    "the same, 12 px": Rule("affine@0.8/12.0"),
    "the same, 20 checked": Rule(checked=20),
    "the same, no outlines": Rule(overrides=(("shape_weight", 0.0),)),
    # Fewer refined and checked: what the two last stages' time buys (each refined box is a crop
    # through XFeat and three heads, each checked one a share of a keypoint crop).
    "the same, 16 refined": Rule(refined=16),
    "the same, 12 refined, 12 checked": Rule(refined=12, checked=12),
    "the same, 10 refined, 10 checked": Rule(refined=10, checked=10),
    "the same, 20 refined, 10 checked": Rule(checked=10),
}
# With every refined box matched (record --checked 0).
RULES_ALL = {
    "the same, 30 refined": Rule(refined=30),
    "the same, every proposal refined": Rule(refined=10_000),
    "the same, every proposal refined, 20 checked": Rule(refined=10_000, checked=20),
    "outlines choose the 20 refined, 5 logits": Rule(pre_outline=5.0),
    "outlines choose the 20 refined, 10 logits": Rule(pre_outline=10.0),
    "the same, outlines of the best 36 only": Rule(pre_outline=10.0, pre_window=36),
    "the same, outlines of the best 28 only": Rule(pre_outline=10.0, pre_window=28),
}


def replay_one(rec: dict, fusion_state: dict, rule: Rule):
    """(hit, recall@10, calibrated top score) of one record under one rule."""
    p1 = np.asarray(rec["p1"])
    p_on, sim = np.asarray(rec["p_on"]), None if rec["sim"] is None else np.asarray(rec["sim"])
    z = logit(p1)
    if rule.pre_outline:
        cos = np.asarray(rec["shape_proposed"], np.float64)
        seen = np.argsort(-z, kind="stable")[: rule.pre_window or None]
        extra = np.zeros_like(z)
        extra[seen] = rule.pre_outline * (cos[seen] - np.median(cos[seen]))
        z = z + extra
    order = np.argsort(-z, kind="stable")
    top = order[: rule.refined]
    p = p1.copy()
    p[top] = fuse(fusion_state, p1[top], p_on[top], None if sim is None else sim[top])
    order = np.concatenate([top[np.argsort(-p[top], kind="stable")], order[rule.refined :]])
    refined = np.zeros(len(p1), bool)
    refined[top] = True
    iou = np.where(refined, rec["iou_refined"], rec["iou"])
    check = order[: min(rule.checked, len(order))]
    counts = np.array([rec["matches"].get(str(int(i)), {}).get(rule.count, 0) for i in check], np.float64)
    fusion = replace(MATCH_FUSION, **dict(rule.overrides))
    p[check] = fuse_matches(p[check], counts, fusion, shape=np.asarray(rec["shape"])[check])
    p = calibrate(p, fusion)
    order = np.concatenate([check[np.argsort(-p[check], kind="stable")], order[len(check) :]])
    return iou[order[0]] >= 0.5, bool((iou[order[:10]] >= 0.5).any()), float(p[order[0]])


def replay(args) -> None:
    fusion_state = get_detector("lite").fusion
    pools = {f: [json.loads(x) for x in f.read_text().splitlines() if x.strip()] for f in args.pools}
    for f, recs in pools.items():
        print(f"{f} ({len(recs)} queries): hit rate / recall@10 / misses below 0.5 / hits below 0.5")
        # Recorded with --checked 0: more boxes matched a query than the default 20, on average.
        every = np.mean([len(r["matches"]) for r in recs]) > CHECKED
        for name, rule in {**RULES, **(RULES_ALL if every else {})}.items():
            rows = [replay_one(r, fusion_state, rule) for r in recs]
            hit = np.array([h for h, _, _ in rows])
            low = np.array([s < 0.5 for _, _, s in rows])
            r10 = np.mean([r for _, r, _ in rows])
            miss_low = low[~hit].mean() if (~hit).any() else float("nan")
            hit_low = low[hit].mean() if hit.any() else float("nan")
            print(f"  {name:44s} {hit.mean():.3f} / {r10:.3f} / {miss_low:.2f} / {hit_low:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record every candidate of each query")
    rec.add_argument("pairs", type=Path)
    rec.add_argument("gt", type=Path, help="ground truth JSONL with the query's bbox")
    rec.add_argument("out", type=Path, help="the records, JSONL")
    rec.add_argument("--limit", type=int, default=None, help="the first this many pairs")
    rec.add_argument("--threads", type=int, default=1)
    rec.add_argument(
        "--checked", type=int, default=CHECKED, help="refined boxes matched, first stage order (0: all)"
    )
    rep = sub.add_parser("replay", help="replay the last stages under each rule")
    rep.add_argument("pools", type=Path, nargs="+")
    args = ap.parse_args()
    record(args) if args.command == "record" else replay(args)


if __name__ == "__main__":
    main()
