"""Class-agnostic proposal sources side by side: recall@K of the object's box and ms a query.

    python scripts/probes/proposal_sources.py PAIRS [PAIRS ...] [--limit 60] [-o rows.jsonl]

For each detector pair (a query with its true box, a reference with its box), every source
proposes boxes in the query and they are ranked two ways: the source's own order, and an HSV
colour histogram's likeness to the reference box (the cheapest ranking that knows the
reference). Recall@K: one of the best K boxes covers the true box at IoU >= 0.5. Sources:

- ``learned``: the lite detector's first stage (its proposal and target heads, before the
  second stage), ranked by its own ranker;
- ``felzenszwalb-S``: scikit-image's graph segments at scale S (on the query at the detector's
  working size), each segment's box and the boxes of adjacent segment pairs;
- ``mser``: OpenCV's maximally stable extremal regions (grey), their boxes;
- ``selective-search``: OpenCV contrib's ``ximgproc.segmentation`` in fast mode, where
  ``cv2.ximgproc`` imports (the project's OpenCV is the main build: install
  opencv-contrib-python-headless elsewhere and put it first on PYTHONPATH to measure it).

Prints a table per pairs file; ``-o`` keeps a row per query and source.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def iou_many(boxes: np.ndarray, gt) -> np.ndarray:
    if len(boxes) == 0:
        return np.zeros(0)
    x0, y0 = np.maximum(boxes[:, 0], gt[0]), np.maximum(boxes[:, 1], gt[1])
    x1, y1 = np.minimum(boxes[:, 2], gt[2]), np.minimum(boxes[:, 3], gt[3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / (area + (gt[2] - gt[0]) * (gt[3] - gt[1]) - inter + 1e-9)


def hsv_hist(img: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    crop = img[max(y0, 0) : max(y1, y0 + 1), max(x0, 0) : max(x1, x0 + 1)]
    if crop.size == 0:
        return np.zeros(8 * 8 * 4, np.float32)
    hsv = cv2.cvtColor(crop, cv2.COLOR_RGB2HSV)
    h = cv2.calcHist([hsv], [0, 1, 2], None, [8, 8, 4], [0, 180, 0, 256, 0, 256]).ravel()
    return h / max(h.sum(), 1e-9)


def by_colour(img: np.ndarray, boxes: np.ndarray, ref_hist: np.ndarray) -> np.ndarray:
    """Boxes ordered by histogram intersection with the reference's."""
    if len(boxes) == 0:
        return boxes
    scores = np.array([np.minimum(hsv_hist(img, b), ref_hist).sum() for b in boxes])
    return boxes[np.argsort(-scores, kind="stable")]


def dedup(boxes: np.ndarray, min_side: float = 4.0) -> np.ndarray:
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    ok = (boxes[:, 2] - boxes[:, 0] >= min_side) & (boxes[:, 3] - boxes[:, 1] >= min_side)
    boxes = np.round(boxes[ok])
    _, first = np.unique(boxes, axis=0, return_index=True)
    return boxes[np.sort(first)]


def felzenszwalb_boxes(img: np.ndarray, scale: float, work: int = 320) -> np.ndarray:
    """The detector's segment proposals (:func:`dvmcli.detect.segments.segment_boxes`), deduplicated
    as the other sources are."""
    from dvmcli.detect.segments import segment_boxes

    return dedup(segment_boxes(img, scale, max_side=work))


def mser_boxes(img: np.ndarray, work: int = 320) -> np.ndarray:
    h, w = img.shape[:2]
    s = min(1.0, work / max(h, w))
    small = cv2.resize(img, (int(w * s), int(h * s)), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    _, bbs = cv2.MSER_create().detectRegions(grey)
    if len(bbs) == 0:
        return np.zeros((0, 4))
    bbs = np.asarray(bbs, float)
    return dedup(np.concatenate([bbs[:, :2], bbs[:, :2] + bbs[:, 2:]], 1) / s)


def selective_search_boxes(img: np.ndarray, work: int = 320) -> np.ndarray | None:
    if not hasattr(cv2, "ximgproc"):
        return None
    h, w = img.shape[:2]
    s = min(1.0, work / max(h, w))
    small = cv2.resize(img, (int(w * s), int(h * s)), interpolation=cv2.INTER_AREA)
    ss = cv2.ximgproc.segmentation.createSelectiveSearchSegmentation()
    ss.setBaseImage(cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
    ss.switchToSelectiveSearchFast()
    r = np.asarray(ss.process(), float).reshape(-1, 4)
    return dedup(np.concatenate([r[:, :2], r[:, :2] + r[:, 2:]], 1) / s)


KS = (1, 10, 50, 100, 10**9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="+", type=Path)
    ap.add_argument("--limit", type=int, default=60)
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args()

    from dvmcli.detect.lite import LiteDetector
    from dvmcli.io.images import load_image
    from dvmcli.io.pairs import parse_pair

    det = LiteDetector()
    rows_out = []
    for pairs_file in args.pairs:
        rows = [json.loads(x) for x in pairs_file.read_text().splitlines() if x.strip()][: args.limit]
        base = pairs_file.resolve().parent
        table: dict[str, dict[str, list]] = {}
        for n, row in enumerate(rows):
            spec = parse_pair(row, base, n + 1)
            if spec.bbox is None:
                continue
            q, r = load_image(spec.query), load_image(spec.ref)
            rbox = spec.ref_bbox or (0, 0, r.shape[1], r.shape[0])
            ref_hist = hsv_hist(r, rbox)
            sources = {}
            t = time.perf_counter()
            boxes, feats, _ = det.proposals(q, spec.prompt, r, spec.ref_bbox)
            order = np.argsort(-det.rank(feats), kind="stable") if len(boxes) else np.zeros(0, int)
            sources["learned"] = (boxes[order], (time.perf_counter() - t) * 1e3)
            for scale in (100, 300):
                t = time.perf_counter()
                b = felzenszwalb_boxes(q, scale)
                sources[f"felzenszwalb-{scale}"] = (b, (time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            sources["mser"] = (mser_boxes(q), (time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            ss = selective_search_boxes(q)
            if ss is not None:
                sources["selective-search"] = (ss, (time.perf_counter() - t) * 1e3)
            for name, (b, ms) in sources.items():
                for how, ranked in (("own", b), ("colour", by_colour(q, b, ref_hist))):
                    ious = iou_many(ranked, spec.bbox)
                    hit = [bool((ious[:k] >= 0.5).any()) for k in KS]
                    table.setdefault(f"{name} / {how}", {"hit": [], "ms": [], "n": []})
                    table[f"{name} / {how}"]["hit"].append(hit)
                    table[f"{name} / {how}"]["ms"].append(ms)
                    table[f"{name} / {how}"]["n"].append(len(b))
                    recall = dict(zip(map(str, KS), hit, strict=True))
                    rows_out.append({"set": str(pairs_file), "id": spec.id, "source": name, "rank": how,
                                     "boxes": len(b), "ms": ms, "recall": recall})  # fmt: skip
        print(f"\n{pairs_file} ({len(next(iter(table.values()))['hit']) if table else 0} queries)")
        ks = " ".join(f"R@{k if k < 10**9 else 'all':>4}" for k in KS)
        print(f"{'source / ranking':34s} {'boxes':>6s} {'ms':>7s} {ks}")
        for name, v in table.items():
            rec = np.mean(v["hit"], axis=0)
            print(f"{name:34s} {np.median(v['n']):6.0f} {np.median(v['ms']):7.1f} "
                  + " ".join(f"{x:6.3f}" for x in rec))  # fmt: skip
    if args.output:
        args.output.write_text("".join(json.dumps(x) + "\n" for x in rows_out))


if __name__ == "__main__":
    main()
