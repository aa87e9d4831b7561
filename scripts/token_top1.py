"""Held-out cross-view token correspondence of a DVMNet: top-1 of co-visible surface points.

    python scripts/token_top1.py WEIGHTS DATA_DIR [--pairs 256] [--max-angle 90] [--seed 12345]

DATA_DIR is a `dvm synth` folder (its meshes give the surface points, as in
training). For each pair, every mesh point seen in both views is looked up in
the reference's token grid; top-1 is the share whose most similar query token
(after cross-attention, the tokens the voxels are made of) is the token the
point falls in. The same pairs for every model (a fixed seed, no jitter).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dvmcli.rotation import load_model
from dvmcli.rotation.network import normalise_images, token_match_loss
from dvmcli.train.data import PairSampler, ViewSet


@torch.inference_mode()
def token_top1(weights: str, data: Path, pairs: int, max_angle: float, seed: int, batch: int = 32) -> dict:
    model = load_model(weights).eval()
    cfg = model.cfg
    views = ViewSet.load([data], surface_points=800)
    sampler = PairSampler(views, cfg.img_size, seed=seed)
    sampler.grid, sampler.n_points, sampler.max_angle_deg = cfg.grid, 256, max_angle
    sampler.rng = np.random.default_rng(seed)
    tops, done = [], 0
    while done < pairs:
        b = sampler.batch(min(batch, pairs - done), jitter=False)
        src, tgt = model.encode(normalise_images(b["ref"]), normalise_images(b["query"]))
        _, top1 = token_match_loss(src, tgt, b["points"], cfg.grid)
        tops.append(float(top1) * b["R"].shape[0])
        done += b["R"].shape[0]
    return {"weights": weights, "data": str(data), "pairs": done, "max_angle_deg": max_angle,
            "token_top1": sum(tops) / done}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("weights")
    ap.add_argument("data", type=Path)
    ap.add_argument("--pairs", type=int, default=256)
    ap.add_argument("--max-angle", type=float, default=90.0)
    ap.add_argument("--seed", type=int, default=12345)
    a = ap.parse_args()
    print(json.dumps(token_top1(a.weights, a.data, a.pairs, a.max_angle, a.seed)))


if __name__ == "__main__":
    main()
