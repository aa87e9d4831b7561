"""The rankers: proposals of the detector on scene pairs, scored by logistic or listwise models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dvmcli.detect.lite import LiteDetector
from dvmcli.detect.ranking import RANK_FEATURES, RANKINGS
from dvmcli.eval.metrics import box_iou
from dvmcli.train.detector.common import _rgb, _scene_pairs, fit_logistic


def collect_rank_data(det: LiteDetector, folder: Path, limit: int | None = None, progress=None):
    """Ranking inputs, labels (IoU >= 0.5), image index and IoU with the target of every proposal
    on a folder's scene pairs: ``(N, F)``, ``(N,)``, ``(N,)``, ``(N,)``."""
    folder = Path(folder)
    rows = _scene_pairs(folder)
    rows = rows[:limit] if limit else rows
    feats, labels, groups, ious = [], [], [], []
    for n, r in enumerate(rows):
        q = _rgb(folder / r["query"])
        ref = _rgb(folder / r["ref"])
        boxes, f, _ = det.proposals(q, r.get("prompt"), ref, r.get("ref_bbox"))
        if not len(boxes):
            continue
        feats.append(f)
        iou = np.array([box_iou(b, r["bbox"]) for b in boxes], np.float64)
        ious.append(iou)
        labels.append((iou >= 0.5).astype(np.float64))
        groups.append(np.full(len(boxes), n))
        if progress:
            progress(n + 1, len(rows))
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(groups), np.concatenate(ious)


def fit_listwise(X: np.ndarray, ious: np.ndarray, groups: np.ndarray, hidden: int = 16,
                 steps: int = 300, lr: float = 1e-2, weight_decay: float = 1e-3,
                 seed: int = 0) -> dict[str, np.ndarray]:  # fmt: skip
    """A one-hidden-layer scorer trained listwise: per image, the softmax over its proposals
    against the target distribution IoU * [IoU >= 0.5] (ListNet), images without a hit left out.

    ``X`` ``(N, F)``, ``ious`` ``(N,)``, ``groups`` ``(N,)`` image ids. Returns ``w1 (H, F)``,
    ``b1 (H,)``, ``w2 (H,)``, ``b2 ()`` with the feature standardisation folded into ``w1``, ``b1``.
    """
    torch.manual_seed(seed)
    _, g = np.unique(groups, return_inverse=True)
    hit = np.zeros(g.max() + 1, bool)
    np.logical_or.at(hit, g, ious >= 0.5)
    keep = hit[g]
    if not keep.any():
        raise ValueError("no image has a proposal with IoU >= 0.5: nothing to rank listwise")
    x = torch.as_tensor(X[keep], dtype=torch.float64)
    _, gi = np.unique(g[keep], return_inverse=True)
    gi = torch.as_tensor(gi)
    n_groups = int(gi.max()) + 1
    t = torch.as_tensor(np.where(ious[keep] >= 0.5, ious[keep], 0.0))
    t = t / torch.zeros(n_groups, dtype=torch.float64).index_add_(0, gi, t)[gi]
    mu, sd = x.mean(0), x.std(0) + 1e-6
    nn = torch.nn
    net = nn.Sequential(nn.Linear(X.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, 1)).double()
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    xs = (x - mu) / sd
    for _ in range(steps):
        z = net(xs)[:, 0]
        zmax = torch.full((n_groups,), -torch.inf, dtype=z.dtype).scatter_reduce(0, gi, z.detach(), "amax")
        e = torch.exp(z - zmax[gi])
        log_norm = torch.log(torch.zeros(n_groups, dtype=z.dtype).index_add_(0, gi, e)) + zmax
        loss = -(t * (z - log_norm[gi])).sum() / n_groups
        opt.zero_grad()
        loss.backward()
        opt.step()
    w1, b1 = net[0].weight.detach(), net[0].bias.detach()
    return {"w1": (w1 / sd).numpy(), "b1": (b1 - (w1 / sd) @ mu).numpy(),
            "w2": net[2].weight.detach()[0].numpy(), "b2": net[2].bias.detach()[0].numpy()}  # fmt: skip


def fit_rankers(X: np.ndarray, y: np.ndarray, groups: np.ndarray | None = None,
                ious: np.ndarray | None = None, hidden: int = 16, seed: int = 0,
                ensemble: int = 4) -> dict[str, torch.Tensor]:  # fmt: skip
    """One ranker per ranking, on the features it uses (the others weigh zero).

    With ``groups`` and ``ious`` (and ``hidden > 0``): the mean of ``ensemble``
    :func:`fit_listwise` scorers of different seeds (one network: their hidden units side by
    side, output weights divided by their number), calibrated into a probability by a
    logistic regression on its score; else logistic regressions on the labels ``y``.
    """
    out = {}
    for name, used in RANKINGS.items():
        cols = [RANK_FEATURES.index(f) for f in used]
        # Listwise needs an image whose proposals hold the target (a tiny fit may have none).
        if groups is None or ious is None or hidden <= 0 or not (ious >= 0.5).any():
            w_sub, b = fit_logistic(X[:, cols], y)
            w = np.zeros(len(RANK_FEATURES))
            w[cols] = w_sub
            out[f"{name}.w"] = torch.tensor(w, dtype=torch.float32)
            out[f"{name}.b"] = torch.tensor(b, dtype=torch.float32)
            continue
        nets = [fit_listwise(X[:, cols], ious, groups, hidden=hidden, seed=seed + k) for k in range(ensemble)]
        m = {"w1": np.concatenate([n["w1"] for n in nets]), "b1": np.concatenate([n["b1"] for n in nets]),
             "w2": np.concatenate([n["w2"] for n in nets]) / ensemble,
             "b2": np.mean([n["b2"] for n in nets])}  # fmt: skip
        w1 = np.zeros((hidden * ensemble, len(RANK_FEATURES)))
        w1[:, cols] = m["w1"]
        score = np.maximum(X[:, cols] @ m["w1"].T + m["b1"], 0) @ m["w2"] + m["b2"]
        a, c = fit_logistic(score[:, None], y)
        parts = {"w1": w1, "b1": m["b1"], "w2": m["w2"], "b2": m["b2"], "a": a[0], "c": c}
        for k, v in parts.items():
            out[f"{name}.{k}"] = torch.tensor(np.asarray(v), dtype=torch.float32)
    return out
