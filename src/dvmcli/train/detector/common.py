"""The loop and the data readers every part of the lite detector's training shares."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


def _warmup(steps: int) -> float:
    """OneCycle's warm-up share: 5%, but at least two steps (it divides by the warm-up length)."""
    return min(0.5, max(0.05, 2.5 / max(steps, 1)))


def _one_cycle(module: torch.nn.Module, lr: float, steps: int):
    """The optimiser every part here trains with: AdamW (weight decay 1e-4) and a one-cycle
    schedule peaking at ``lr`` over ``steps`` (:func:`_warmup`)."""
    opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=_warmup(steps))
    return opt, sched


def _fit_head(head, opt, sched, steps: int, draw, evaluate, score, log: dict, progress=None,
              time_budget_s: float | None = None, *, loss_fn) -> dict:  # fmt: skip
    """The loop the heads share: ``loss_fn(head(inputs), targets)`` on ``draw()`` batches
    (``(inputs, targets)``), an ``evaluate()`` record every 500 steps and at the end, and the
    weights of the record with the lowest ``score(record)`` kept. Returns ``log``, filled."""
    t0 = time.perf_counter()
    head.train()
    done, best = 0, None
    for step in range(steps):
        x, targets = draw()
        loss, parts = loss_fn(head(x), targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        done = step + 1
        if step % 50 == 0:
            log["train"].append({"step": step, "loss": float(loss.detach()), **parts})
        last = step + 1 == steps or bool(time_budget_s and time.perf_counter() - t0 > time_budget_s)
        if (step + 1) % 500 == 0 or last:
            rec = {"step": step + 1, "wall_s": time.perf_counter() - t0, **evaluate()}
            log["val"].append(rec)
            if best is None or score(rec) < best[0]:
                state = {k: v.detach().clone() for k, v in head.state_dict().items()}
                best = (score(rec), step + 1, state)
        if progress:
            progress(step + 1, steps, float(loss.detach()))
        if last:
            break
    if best is not None:
        head.load_state_dict(best[2])
        log["best_step"] = best[1]
    head.eval()
    log["steps"], log["wall_s"] = done, time.perf_counter() - t0
    return log


def _jsonl(path: Path) -> list[dict]:
    """The rows of a .jsonl file (blank lines skipped)."""
    return [json.loads(x) for x in Path(path).read_text().splitlines() if x.strip()]


def _scene_pairs(folder: Path) -> list[dict]:
    """The rows of a `dvm synth --scenes` folder's scene_pairs.jsonl."""
    return _jsonl(Path(folder) / "scene_pairs.jsonl")


def _scenes(folder: Path) -> list[dict]:
    """The rows of a `dvm synth --scenes` folder's scenes.jsonl."""
    return _jsonl(Path(folder) / "scenes.jsonl")


def _held_out(rng: np.random.Generator, groups: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the held-out and the training items: ``share`` of the groups (at least one),
    each with all its items."""
    ids = np.unique(groups)
    held = rng.choice(ids, max(1, int(len(ids) * share)), replace=False)
    is_val = np.isin(groups, held)
    return np.nonzero(is_val)[0], np.nonzero(~is_val)[0]


PAD_GREY = 114  # what letterboxed images are padded with (YOLO's grey)


def _letterbox(img: np.ndarray, size: int, nearest: bool = False) -> tuple[np.ndarray, float]:
    """``img`` ``(H, W[, C])`` resized so its longer side is ``size`` (its aspect kept) and padded at
    the bottom and right to ``(size, size)``: grey for images, 0 for label images (``nearest``).
    Returns it and the scale. A square image is only resized, as before non-square scenes existed."""
    h, w = img.shape[:2]
    s = size / max(h, w)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    small = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)
    if (nw, nh) == (size, size):
        return small, s
    out = np.full((size, size, *img.shape[2:]), 0 if nearest else PAD_GREY, img.dtype)
    out[:nh, :nw] = small
    return out, s


def _rgb(path: Path) -> np.ndarray:
    """A rendered image as ``(H, W, 3)`` uint8 RGB."""
    return np.asarray(Image.open(path).convert("RGB"))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3) -> tuple[np.ndarray, float]:
    """Weights and bias of an L2-regularised logistic regression (L-BFGS)."""
    Xt, yt = torch.as_tensor(X, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
    w = torch.zeros(X.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(Xt @ w + b, yt) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy(), float(b.detach())


def _jitter(rng: np.random.Generator, box, n: int, shift: float = 0.2, scale: float = 0.3) -> np.ndarray:
    """``n`` boxes around ``box``: centre moved by N(0, shift) box sides, each side's length scaled
    by exp(N(0, scale)) on top of a common exp(N(0, scale / 2)): ``(n, 4)``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = x1 - x0, y1 - y0
    cx = (x0 + x1) / 2 + rng.normal(0, shift, n) * w
    cy = (y0 + y1) / 2 + rng.normal(0, shift, n) * h
    common = rng.normal(0, scale / 2, n)
    bw = w * np.exp(common + rng.normal(0, scale, n))
    bh = h * np.exp(common + rng.normal(0, scale, n))
    return np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)


def _instance_boxes(labels: np.ndarray, min_pixels: int = 40) -> dict[int, list[float]]:
    """The box of each instance of a label image (0: background) with at least ``min_pixels``."""
    from dvmcli.synth.dataset import mask_box

    masks = {int(v): labels == v for v in np.unique(labels) if v != 0}
    return {v: mask_box(m) for v, m in masks.items() if int(m.sum()) >= min_pixels}


def _shaken(rng: np.random.Generator, box, amount: float) -> np.ndarray:
    """``box`` with its centre moved by up to ``amount`` of its sides and each side scaled by up
    to exp(2 ``amount``): what a refined box looks like next to the true one."""
    b = np.asarray(box, np.float64)
    cx, cy, w, h = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b[2] - b[0], b[3] - b[1]
    cx += rng.uniform(-amount, amount) * w
    cy += rng.uniform(-amount, amount) * h
    w *= np.exp(rng.uniform(-amount, amount) * 2)
    h *= np.exp(rng.uniform(-amount, amount) * 2)
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
