"""Compare DVMNet configs on this machine: params, GFLOP/pair, inference ms/pair, training pairs/s.

python benchmarks/bench_configs.py [--threads 2] [--batch 32]
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import replace

import torch
from torch.utils.flop_counter import FlopCounterMode

from dvmcli.rotation.network import CONFIGS, DVMNet, count_params, dvmnet_loss

CANDIDATES = {
    "lite": CONFIGS["lite"],
    "lite-d6": replace(CONFIGS["lite"], enc_depth=6),
    "lite-w192": replace(CONFIGS["lite"], enc_dim=192, enc_heads=3, cross_heads=3),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(args.threads)
    for name, cfg in CANDIDATES.items():
        m = DVMNet(cfg).eval()
        x = torch.randn(1, 3, cfg.img_size, cfg.img_size)
        with FlopCounterMode(display=False) as fc:
            m(x, x)
        with torch.inference_mode():
            for _ in range(3):
                m(x, x)
            t = time.perf_counter()
            for _ in range(20):
                m(x, x)
            infer = (time.perf_counter() - t) / 20 * 1e3
        m.train()
        B = args.batch
        xb = torch.randn(B, 3, cfg.img_size, cfg.img_size)
        tg = torch.rand(B, 4, cfg.img_size, cfg.img_size)
        R = torch.eye(3).expand(B, 3, 3)
        opt = torch.optim.AdamW(m.parameters())
        t = time.perf_counter()
        for _ in range(3):
            loss, _ = dvmnet_loss(m(xb, xb), R, tg, tg, 1.0, cfg.patch_size)
            opt.zero_grad()
            loss.backward()
            opt.step()
        train = 3 * B / (time.perf_counter() - t)
        print(f"{name}: {count_params(m) / 1e6:.2f} M params, {fc.get_total_flops() / 1e9:.2f} GFLOP/pair, "
              f"{infer:.1f} ms/pair inference, {train:.1f} training pairs/s")  # fmt: skip


if __name__ == "__main__":
    main()
