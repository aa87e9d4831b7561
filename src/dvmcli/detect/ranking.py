"""The lite detector's first-stage ranking: each proposal's features and their learned scorers.

:func:`rank_features` describes a box of the working image by its objectness, the prompt's colour
in it, how much of it is foreground, and, with a reference, how its averaged descriptors, colours,
cells and learned embedding resemble the reference's, and what the target head says there
(:data:`RANK_FEATURES`). :func:`rank` turns them into the probability that the box is the object.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

from dvmcli.detect.maps import STRIDE, colour_index, region_histogram

if TYPE_CHECKING:
    from dvmcli.detect.reference import Reference

__all__ = ["RANKINGS", "RANK_FEATURES", "rank", "rank_features"]

# The ranking's inputs, in order; each ranking uses a subset (the paper's ablation).
# "segment": 1 for a box of dvmcli.detect.segments, 0 for the heads' (rankers can weigh the source).
RANK_FEATURES = ("objectness", "colour", "similarity", "histogram", "chamfer", "mutual", "appearance", "fill",
                 "coverage", "target", "target_iou", "segment")  # fmt: skip
RANKINGS = {
    "prompt": ("objectness", "colour", "fill", "coverage"),  # what the prompt and the proposal head say
    # the reference alone
    "reference": (
        "similarity",
        "histogram",
        "chamfer",
        "mutual",
        "appearance",
        "target",
        "target_iou",
        "segment",
    ),
    "both": RANK_FEATURES,
}


def _summed_area(x: np.ndarray) -> np.ndarray:
    """``(h, w)`` or ``(C, h, w)`` float32 -> ``(h + 1, w + 1)`` or ``(C, h + 1, w + 1)`` float64
    summed-area table (a zero row and column first); OpenCV's, channel by channel, is several
    times numpy's two cumsums."""
    x = np.ascontiguousarray(x, np.float32)
    if x.ndim == 2:
        return cv2.integral(x, sdepth=cv2.CV_64F)
    return np.stack([cv2.integral(c, sdepth=cv2.CV_64F) for c in x])


def _box_sums(sat: np.ndarray, x0, y0, x1, y1) -> np.ndarray:
    """Sums over ``[y0, y1) x [x0, x1)`` of the map behind :func:`_summed_area` ``sat``; integer
    bounds ``(N,)`` -> ``(..., N)``."""
    return sat[..., y1, x1] - sat[..., y0, x1] - sat[..., y1, x0] + sat[..., y0, x0]


def rank_features(work: np.ndarray, inp: torch.Tensor, out: torch.Tensor, boxes: np.ndarray,
                  objectness: np.ndarray, like: np.ndarray | None, ref: Reference | None,
                  tgt: torch.Tensor | None = None,
                  app: torch.Tensor | None = None,
                  index: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """``(N, len(RANK_FEATURES))`` ranking inputs of boxes in working px.

    ``like``: the prompt's colour likelihood over ``work`` (:func:`_colour_map`), or None.
    ``tgt``: the target head's output ``(6, h, w)`` (:meth:`target_map`), or None.
    ``app``: the appearance head's cell embeddings ``(D, h, w)`` of ``inp`` (the appearance
    feature stays 0 without them). ``index``: ``work``'s :func:`~dvmcli.detect.maps.colour_index`
    if the caller has it.
    """
    Hc, Wc = inp.shape[-2:]
    H, W = work.shape[:2]
    fg = torch.sigmoid(out[5])
    fg_px = cv2.resize(fg.numpy(), (W, H), interpolation=cv2.INTER_LINEAR)
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    feats = np.zeros((len(b), len(RANK_FEATURES)))
    if not len(b):
        return feats
    # Every box's integer bounds at once; the sums over boxes come from summed-area tables, so
    # the cost is one pass over each map instead of one slice a box.
    x0 = np.clip(np.floor(b[:, 0]), 0, W - 1).astype(int)
    y0 = np.clip(np.floor(b[:, 1]), 0, H - 1).astype(int)
    x1 = np.clip(np.ceil(b[:, 2]), x0 + 1, W).astype(int)
    y1 = np.clip(np.ceil(b[:, 3]), y0 + 1, H).astype(int)
    area = ((x1 - x0) * (y1 - y0)).astype(np.float64)
    fg_sat = _summed_area(fg_px)
    obj = np.asarray(objectness, np.float64)
    feats[:, 0] = np.log(obj + 1e-4) - np.log1p(-np.minimum(obj, 0.9999))
    # Box quality: how much of the box is object, and how much of the object nearby it holds
    # (a box cutting through an object, or around two, scores low).
    inside = _box_sums(fg_sat, x0, y0, x1, y1)
    ex, ey = (x1 - x0) // 4 + 1, (y1 - y0) // 4 + 1
    around = _box_sums(fg_sat, np.maximum(x0 - ex, 0), np.maximum(y0 - ey, 0),
                       np.minimum(x1 + ex, W), np.minimum(y1 + ey, H))  # fmt: skip
    feats[:, 7] = inside / area
    feats[:, 8] = inside / np.maximum(around, 1e-6)
    # Pixel weights are the foreground map + 1e-3: a box on background still has a weight.
    if like is not None:
        wpx = fg_px + 1e-3
        feats[:, 1] = _box_sums(_summed_area(like * wpx), x0, y0, x1, y1) / (inside + 1e-3 * area)
    if tgt is not None:
        # The target heatmap's best peak over the box's middle half (its centre cell at least),
        # and the soft IoU of the box with the target's foreground.
        t_heat = torch.sigmoid(tgt[0]).numpy()
        t_fg = cv2.resize(torch.sigmoid(tgt[5]).numpy(), (W, H), interpolation=cv2.INTER_LINEAR)
        mx, my = (b[:, 2] - b[:, 0]) / 4, (b[:, 3] - b[:, 1]) / 4
        tc0 = np.clip((b[:, 0] + mx) // STRIDE, 0, Wc - 1).astype(int)
        tr0 = np.clip((b[:, 1] + my) // STRIDE, 0, Hc - 1).astype(int)
        tc1 = np.clip(np.ceil((b[:, 2] - mx) / STRIDE), tc0 + 1, Wc).astype(int)
        tr1 = np.clip(np.ceil((b[:, 3] - my) / STRIDE), tr0 + 1, Hc).astype(int)
        cells = zip(tr0, tr1, tc0, tc1, strict=True)
        peak = np.array([t_heat[r0:r1, c0:c1].max() for r0, r1, c0, c1 in cells], np.float64)
        feats[:, 9] = np.log(peak + 1e-4) - np.log1p(-np.minimum(peak, 0.9999))
        t_in = _box_sums(_summed_area(t_fg), x0, y0, x1, y1)
        feats[:, 10] = t_in / np.maximum(float(t_fg.sum(dtype=np.float64)) + area - t_in, 1e-6)
    if ref is None:
        return feats
    c0, r0 = np.minimum(x0 // STRIDE, Wc - 1), np.minimum(y0 // STRIDE, Hc - 1)
    c1 = np.minimum(np.maximum(c0 + 1, -(-x1 // STRIDE)), Wc)
    r1 = np.minimum(np.maximum(r0 + 1, -(-y1 // STRIDE)), Hc)
    fg_c = fg.numpy()
    # The box's foreground-weighted mean descriptor (cell weights: foreground + 1e-3).
    mean = _box_sums(_summed_area(inp[0, :64].numpy() * (fg_c + 1e-3)), c0, r0, c1, r1)  # (64, N)
    mean /= np.maximum(np.linalg.norm(mean, axis=0), 1e-12)
    side = np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
    gap = np.abs(np.log(np.maximum(side, 1.0)[:, None] / np.array([rs.object_px for rs in ref.scales])))
    pick = gap.argmin(1)  # the reference scale nearest each box's size
    if app is not None:
        # Cell weights: the confident foreground, + 1e-4 so a box on background has an embedding.
        pooled = _box_sums(_summed_area(app.numpy() * (fg_c * (fg_c > 0.5) + 1e-4)), c0, r0, c1, r1)
        pooled /= np.maximum(np.linalg.norm(pooled, axis=0), 1e-12)
    if index is None:
        index = colour_index(work)
    flat = inp[0, :64].flatten(1)
    for k, rs in enumerate(ref.scales):
        sel = np.nonzero(pick == k)[0]
        if not len(sel):
            continue
        # Products and sums, not numpy's matmul: its BLAS threads would then spin against torch's.
        feats[sel, 2] = (rs.mean.double().numpy()[:, None] * mean[:, sel]).sum(0)
        if app is not None and rs.embedding is not None:
            feats[sel, 6] = (rs.embedding.double().numpy()[:, None] * pooled[:, sel]).sum(0)
        for n in sel:
            wpx = fg_px[y0[n] : y1[n], x0[n] : x1[n]] + 1e-3
            hist = region_histogram(index[y0[n] : y1[n], x0[n] : x1[n]], wpx)
            feats[n, 3] = float(np.sqrt(hist * rs.hist).sum())
        if not len(rs.cells):
            continue
        # Each reference cell's cosine to every query cell, once; a box reads its window.
        sim = (rs.cells @ flat).numpy().reshape(-1, Hc, Wc)  # (M, Hc, Wc)
        best_ref = sim.argmax(0)  # each query cell's nearest reference cell, whatever the box
        rows = np.arange(len(rs.cells))
        for n in sel:
            win = sim[:, r0[n] : r1[n], c0[n] : c1[n]].reshape(len(rows), -1)
            top, arg = win.max(1), win.argmax(1)
            w = c1[n] - c0[n]
            back = best_ref[r0[n] + arg // w, c0[n] + arg % w]
            feats[n, 4] = float(top.mean())
            feats[n, 5] = float(((back == rows) & (top > 0.7)).mean())
    return feats


def rank(ranker: dict[str, torch.Tensor], feats: np.ndarray, ranking: str) -> np.ndarray:
    """Probability that each proposal is the object, ``(N,)``, under a ranking (LiteConfig.ranking).

    A ranking is a logistic regression (``NAME.w``, ``NAME.b``) or a one-hidden-layer
    network scored listwise (``NAME.w1``, ``.b1``, ``.w2``, ``.b2``) whose score is
    calibrated into a probability by ``sigmoid(NAME.a * score + NAME.c)``.
    """
    r = {k[len(ranking) + 1 :]: v.double().numpy() for k, v in ranker.items()
         if k.startswith(ranking + ".")}  # fmt: skip
    if "w1" in r:
        hidden = np.maximum(feats @ r["w1"].T + r["b1"], 0.0)
        z = float(r["a"]) * (hidden @ r["w2"] + float(r["b2"])) + float(r["c"])
    elif "w" in r:
        z = feats @ r["w"] + float(r["b"])
    else:  # untrained: objectness and colour only, by hand
        z = feats[:, 0] + 4.0 * feats[:, 1]
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
