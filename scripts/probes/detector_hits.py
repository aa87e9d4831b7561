"""The lite detector alone on sets of pairs with query boxes: hit, recall@10, AUROC of bbox.score, ms.

    python scripts/probes/detector_hits.py SET/pairs.jsonl [SET2/pairs.jsonl ...] [--limit N] [--threads 2]
        [--json out.json] [--set KEY=VALUE ...]

Each pair's query box (its pairs line's ``bbox``) is the truth and is not given to the detector;
the reference box is. A hit: the top box at IoU >= 0.5 with the truth; recall@10: one of the best
ten (``Detection.proposals``) is; the AUROC is of ``bbox.score`` for hit against miss. ``--set``
overrides a field of :class:`~dvmcli.detect.lite.LiteConfig` (``--set segment_proposals=10``).
Prints one row a set and every set together.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dvmcli.detect import get_detector
from dvmcli.eval.metrics import auroc, box_iou
from dvmcli.io.images import load_image
from dvmcli.io.pairs import read_pairs


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", type=Path, nargs="+")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write every query's row here")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    overrides = {k: _value(v) for k, v in (s.split("=", 1) for s in args.set)}
    det = get_detector("lite", **overrides)
    rows, table = [], []
    for path in args.pairs:
        name = path.parent.name + ("" if path.name == "pairs.jsonl" else f"/{path.stem}")
        cache: dict[str, np.ndarray] = {}
        mine = []
        for _, spec, _ in read_pairs(path):
            if isinstance(spec, Exception) or spec.bbox is None:
                continue
            if args.limit and len(mine) >= args.limit:
                break
            q = load_image(spec.query)
            ref = cache.setdefault(str(spec.ref), load_image(spec.ref))
            t = time.perf_counter()
            d = det(q, prompt=spec.prompt, reference=ref, reference_box=spec.ref_bbox)
            ms = 1e3 * (time.perf_counter() - t)
            ious = [box_iou(np.asarray(p["xyxy"]), np.asarray(spec.bbox)) for p in d.proposals] or [0.0]
            top = box_iou(np.asarray(d.xyxy), np.asarray(spec.bbox)) if d.source == "detector" else 0.0
            mine.append({"set": name, "id": spec.id, "iou": top, "hit": bool(top >= 0.5),
                         "r10": bool(max(ious[:10]) >= 0.5), "score": d.score, "ms": ms})  # fmt: skip
        rows += mine
        table.append((name, mine))
    table.append(("all", rows))
    print(f"{'set':28s} {'n':>4s} {'hit':>6s} {'R@10':>6s} {'AUROC':>6s} {'ms':>7s}")
    for name, r in table:
        if not r:
            continue
        hit = np.array([x["hit"] for x in r])
        a = auroc([x["score"] for x in r], hit)
        print(f"{name:28s} {len(r):4d} {hit.mean():6.3f} {np.mean([x['r10'] for x in r]):6.3f} "
              f"{'-' if a is None else f'{a:.3f}':>6s} {np.median([x['ms'] for x in r]):7.1f}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows))


if __name__ == "__main__":
    main()
