"""XFeat on a pair's two crops: one forward each, or both in one batched forward.

    python benchmarks/batched_xfeat.py PAIRS [--pairs 4] [--reps 5] [--threads 2] [--sides 512 288]

Resizes each pair's two whole images to each side and prints the median
milliseconds of the two ways (the first four timings dropped as warm-up).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from dvmcli.features import get_extractor
from dvmcli.features.extractors import _to_tensor
from dvmcli.io.images import load_image
from dvmcli.io.pairs import read_pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", type=Path)
    ap.add_argument("--pairs", dest="n", type=int, default=4)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sides", type=int, nargs="+", default=[512, 288])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ex = get_extractor("xfeat")
    specs = [s for _, s, _ in read_pairs(args.pairs) if not isinstance(s, Exception)][: args.n]
    images = [(load_image(s.ref), load_image(s.query)) for s in specs]
    for side in args.sides:
        alone, batched = [], []
        for _ in range(args.reps):
            for ref, query in images:
                a, b = (cv2.resize(x, (side, side), interpolation=cv2.INTER_AREA) for x in (ref, query))
                t0 = time.perf_counter()
                ex(a), ex(b)
                t1 = time.perf_counter()
                x = torch.cat([_to_tensor(a), _to_tensor(b)]).contiguous(memory_format=torch.channels_last)
                with torch.inference_mode():
                    ex.model.detectAndCompute(x)
                t2 = time.perf_counter()
                alone.append(t1 - t0)
                batched.append(t2 - t1)
        print(f"{side} px: one forward each {1e3 * np.median(alone[4:]):.1f} ms, "
              f"both batched {1e3 * np.median(batched[4:]):.1f} ms (medians, two crops)")  # fmt: skip


if __name__ == "__main__":
    main()
