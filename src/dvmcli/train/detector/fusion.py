"""The second stage's score fusion: a logistic regression over the refined candidates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dvmcli.detect.lite import LiteDetector
from dvmcli.eval.metrics import box_iou
from dvmcli.train.detector.common import _rgb, _scene_pairs, fit_logistic


def collect_fusion_data(det: LiteDetector, folder: Path, limit: int | None = None, progress=None):
    """The second stage's candidates on a folder's scene pairs: ``(N, 2)``
    :func:`~dvmcli.detect.refine.fuse_inputs` (``(N, 3)`` with a verifier), ``(N,)`` labels (the
    refined box at IoU >= 0.5 with the target) and ``(N,)`` pair indices. ``det`` needs a
    refinement head."""
    from dvmcli.detect.refine import fuse_inputs

    if det.refiner is None or det.appearance is None or det.target is None:
        raise ValueError("the detector has no refinement head (or the heads it reads): nothing to fuse")
    folder = Path(folder)
    rows = _scene_pairs(folder)
    rows = rows[:limit] if limit else rows
    X, y, g = [], [], []
    for n, r in enumerate(rows):
        q = _rgb(folder / r["query"])
        ref_img = _rgb(folder / r["ref"])
        boxes, feats, _ = det.proposals(q, r.get("prompt"), ref_img, r.get("ref_bbox"))
        if len(boxes):
            p = det.rank(feats)
            order = np.argsort(-p, kind="stable")
            k = max(det.config.second_stage, 1)
            top, refined, p_on, sim = det.refine_best(q, ref_img, r.get("ref_bbox"), boxes, order, k)
            X.append(fuse_inputs(p[top], p_on, sim))
            y.append(np.array([box_iou(b, r["bbox"]) >= 0.5 for b in refined], np.float64))
            g.append(np.full(len(top), n))
        if progress:
            progress(n + 1, len(rows))
    if not X:
        raise ValueError(f"{folder}: no proposals on any scene pair")
    return np.concatenate(X), np.concatenate(y), np.concatenate(g)


def fit_fusion(X: np.ndarray, y: np.ndarray) -> dict[str, torch.Tensor]:
    """The second stage's score fusion (:func:`~dvmcli.detect.refine.fuse`): a logistic regression."""
    w, b = fit_logistic(X, y)
    return {"w": torch.tensor(w, dtype=torch.float32), "b": torch.tensor(b, dtype=torch.float32)}
