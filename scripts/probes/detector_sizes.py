"""The lite detector alone at several working sizes: hit rate, recall@10 and milliseconds.

    python scripts/probes/detector_sizes.py PAIRS GT --sizes 448,576,640 [--limit N] [--threads 1]

Every query runs at exactly each size (``LiteConfig(working_size=S, max_working_size=None)``),
whatever its own size; the reference box is the pair's. A hit is the top box at IoU >= 0.5
with the ground truth's, recall@10 a box at IoU >= 0.5 among the top box and the reported
proposals (the definitions of ``dvm eval``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dvmcli.detect.lite import LiteConfig, LiteDetector
from dvmcli.eval.metrics import box_iou
from dvmcli.io.images import load_image


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", type=Path)
    ap.add_argument("gt", type=Path)
    ap.add_argument("--sizes", default="448,576,640")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = [json.loads(x) for x in args.pairs.read_text().splitlines() if x.strip()][: args.limit]
    gts = {g["id"]: g for g in (json.loads(x) for x in args.gt.read_text().splitlines() if x.strip())}

    def image(p: str) -> np.ndarray:
        path = Path(p)
        return load_image(path if path.is_absolute() else args.pairs.parent / path)

    for size in (int(s) for s in args.sizes.split(",")):
        det = LiteDetector(LiteConfig(working_size=size, max_working_size=None))
        hits, recall, ms = [], [], []
        for row in rows:
            query, ref = image(row["query"]), image(row["ref"])
            t0 = time.perf_counter()
            d = det(query, prompt=row.get("prompt"), reference=ref, reference_box=row.get("ref_bbox"))
            ms.append(1e3 * (time.perf_counter() - t0))
            truth = gts[row["id"]]["bbox"]
            boxes = [d.xyxy] + [p["xyxy"] for p in d.proposals]
            hits.append(box_iou(d.xyxy, truth) >= 0.5)
            recall.append(any(box_iou(b, truth) >= 0.5 for b in boxes[:10]))
        print(f"{args.pairs.parent.name} at {size} px ({len(rows)} pairs): hit {np.mean(hits):.3f}, "
              f"recall@10 {np.mean(recall):.3f}, {np.median(ms):.0f} ms median")  # fmt: skip


if __name__ == "__main__":
    main()
