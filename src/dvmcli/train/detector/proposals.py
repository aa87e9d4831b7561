"""The proposal head: scene inputs cached once, CenterNet targets and losses (focal loss on the
centre heatmap, L1 on offset and log size, BCE on the foreground map)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from dvmcli.detect.heads import ProposalHead
from dvmcli.detect.maps import STRIDE, head_inputs
from dvmcli.train.detector.common import _fit_head, _letterbox, _one_cycle, _rgb, _scenes


def centernet_targets(labels: np.ndarray, hc: int, wc: int) -> dict[str, np.ndarray]:
    """Per-cell targets from an instance-label image ``(H, W)`` (0: background), for a ``(hc, wc)`` grid.

    Returns ``heat (hc, wc)`` (Gaussian bumps, exactly 1 at each centre cell),
    ``fg (hc, wc)`` (fraction of object pixels), ``centres (K, 2)`` (row, col),
    ``offset (K, 2)`` (x, y sub-cell fraction) and ``size (K, 2)`` (log w, log h in cells).
    """
    H, W = labels.shape
    sx, sy = wc / W, hc / H
    heat = np.zeros((hc, wc), np.float32)
    centres, offsets, sizes = [], [], []
    yy, xx = np.mgrid[0:hc, 0:wc]
    for v in np.unique(labels):
        if v == 0:
            continue
        ys, xs = np.nonzero(labels == v)
        if len(xs) < 12:
            continue
        x0, x1, y0, y1 = xs.min() * sx, (xs.max() + 1) * sx, ys.min() * sy, (ys.max() + 1) * sy
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        c, r = min(int(cx), wc - 1), min(int(cy), hc - 1)
        sigma = max(0.5, max(x1 - x0, y1 - y0) / 6)
        heat = np.maximum(heat, np.exp(-((xx - c) ** 2 + (yy - r) ** 2) / (2 * sigma**2)))
        heat[r, c] = 1.0
        centres.append((r, c))
        offsets.append((min(max(cx - c, 0.01), 0.99), min(max(cy - r, 0.01), 0.99)))
        sizes.append((math.log(max(x1 - x0, 0.25)), math.log(max(y1 - y0, 0.25))))
    fg = cv2.resize((labels > 0).astype(np.float32), (wc, hc), interpolation=cv2.INTER_AREA)
    return {
        "heat": heat,
        "fg": fg,
        "centres": np.asarray(centres, np.int64).reshape(-1, 2),
        "offset": np.asarray(offsets, np.float32).reshape(-1, 2),
        "size": np.asarray(sizes, np.float32).reshape(-1, 2),
    }


def _zoom(rng, img, lab, targets):
    """A square crop around a random target, 45-80% of the scene's side."""
    H, W = lab.shape
    side = int(rng.uniform(0.45, 0.8) * min(H, W))
    if targets:
        b = targets[int(rng.integers(len(targets)))]["bbox"]
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    else:
        cx, cy = W / 2, H / 2
    x0 = int(np.clip(cx - side / 2 + rng.uniform(-0.15, 0.15) * side, 0, W - side))
    y0 = int(np.clip(cy - side / 2 + rng.uniform(-0.15, 0.15) * side, 0, H - side))
    return img[y0 : y0 + side, x0 : x0 + side], lab[y0 : y0 + side, x0 : x0 + side]


@torch.inference_mode()
def cache_scene_inputs(folders: list[Path], out: Path | None = None, size: int = 320, seed: int = 0,
                       progress=None) -> dict:  # fmt: skip
    """Head inputs and targets of every scene (and one zoomed crop of it); also saved to ``out`` if given."""
    from dvmcli.features import get_extractor

    ext = get_extractor("xfeat")
    rng = np.random.default_rng(seed)
    items = []
    for folder in folders:
        items += [(Path(folder), sc) for sc in _scenes(folder)]
    inputs, targets = [], []
    t0 = time.perf_counter()
    for n, (folder, sc) in enumerate(items, 1):
        img = _rgb(folder / sc["image"])
        lab = np.asarray(Image.open(folder / sc["masks"]))
        for view in (0, 1):
            im, lb = (img, lab) if view == 0 else _zoom(rng, img, lab, sc["targets"])
            # The zoomed view is square; a non-square scene keeps its aspect, padded to square.
            work, _ = _letterbox(im, size)
            lb, _ = _letterbox(lb, size, nearest=True)
            x = torch.from_numpy(work).permute(2, 0, 1)[None].float() / 255
            inp = head_inputs(ext, x)[0]
            inputs.append(inp.half())
            targets.append(centernet_targets(lb, size // STRIDE, size // STRIDE))
        if progress:
            progress(n, len(items))
    data = {"inputs": torch.stack(inputs), "targets": targets, "size": size,
            "scenes": len(items), "wall_s": time.perf_counter() - t0}  # fmt: skip
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        torch.save(data, out)
    return data


def head_loss(out: torch.Tensor, targets: list[dict]) -> tuple[torch.Tensor, dict]:
    """CenterNet losses on a batch: ``out`` ``(B, 6, h, w)``, one target dict per item."""
    B = out.shape[0]
    heat_gt = torch.stack([torch.from_numpy(t["heat"]) for t in targets])
    fg_gt = torch.stack([torch.from_numpy(t["fg"]) for t in targets])
    p = torch.sigmoid(out[:, 0]).clamp(1e-4, 1 - 1e-4)
    pos = heat_gt >= 1.0
    n_pos = max(int(pos.sum()), 1)
    focal = (
        -(torch.log(p) * (1 - p) ** 2 * pos).sum()
        - (torch.log(1 - p) * p**2 * (1 - heat_gt) ** 4 * ~pos).sum()
    )
    focal = focal / n_pos
    off_l, size_l = out.new_zeros(()), out.new_zeros(())
    for b, t in enumerate(targets):
        if len(t["centres"]) == 0:
            continue
        r, c = torch.from_numpy(t["centres"][:, 0]), torch.from_numpy(t["centres"][:, 1])
        off = torch.sigmoid(out[b, 1:3, r, c]).T
        off_l = off_l + F.l1_loss(off, torch.from_numpy(t["offset"]), reduction="sum")
        size_l = size_l + F.l1_loss(out[b, 3:5, r, c].T, torch.from_numpy(t["size"]), reduction="sum")
    off_l, size_l = off_l / n_pos, size_l / n_pos
    fg_l = F.binary_cross_entropy_with_logits(out[:, 5], fg_gt)
    loss = focal + off_l + 0.5 * size_l + fg_l
    parts = {
        k: float(v.detach()) for k, v in (("focal", focal), ("offset", off_l), ("size", size_l), ("fg", fg_l))
    }
    parts["B"] = B
    return loss, parts


def train_head(cache: dict, steps: int, batch: int = 16, lr: float = 2e-3, seed: int = 0,
               init: ProposalHead | None = None, val_share: float = 0.05, progress=None,
               time_budget_s: float | None = None) -> tuple[ProposalHead, dict]:  # fmt: skip
    """Fit a ProposalHead on cached inputs; returns it and a log with held-out losses."""
    torch.manual_seed(seed)
    head = init or ProposalHead()
    X, T = cache["inputs"], cache["targets"]
    n = len(T)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_val = max(1, int(n * val_share))
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    opt, sched = _one_cycle(head, lr, steps)
    log = {"train": [], "val": []}

    def evaluate():
        head.eval()
        tot, k = {}, 0
        with torch.no_grad():
            for i in range(0, len(val_idx), 64):
                idx = val_idx[i : i + 64]
                _, parts = head_loss(head(X[idx].float()), [T[j] for j in idx])
                for key, v in parts.items():
                    tot[key] = tot.get(key, 0.0) + v * len(idx)
                k += len(idx)
        head.train()
        return {key: v / k for key, v in tot.items() if key != "B"}

    def draw():
        idx = rng.choice(tr_idx, batch, replace=False)
        return X[idx].float(), [T[j] for j in idx]

    # The held-out loss rises once the head overfits: keep its best evaluation.
    def held_out_loss(rec):
        return rec["focal"] + rec["offset"] + 0.5 * rec["size"] + rec["fg"]

    _fit_head(head, opt, sched, steps, draw, evaluate, held_out_loss, log, progress, time_budget_s,
              loss_fn=head_loss)  # fmt: skip
    return head, log
