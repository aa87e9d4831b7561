"""The second stage's refinement head: box deltas on a zoomed crop around jittered boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dvmcli.detect.lite import LiteDetector
from dvmcli.eval.metrics import box_iou
from dvmcli.train.detector.common import _fit_head, _held_out, _jitter, _one_cycle, _rgb, _scene_pairs


def refine_items(det: LiteDetector, folder: Path, limit: int | None = None, seed: int = 0, top: int = 3,
                 jitters: int = 2, on_iou: float = 0.25, start: int = 0, shift: float = 0.2,
                 scale: float = 0.3, progress=None) -> dict:  # fmt: skip
    """Training items of the refinement head from one folder's scene pairs.

    The pairs ``start`` to ``start + limit``. Per pair, the candidates are the detector's ``top``
    best proposals (its real errors; ``top=0``: none, and the detector's first stage is not run),
    ``jitters`` boxes around the target (:func:`_jitter` with ``shift`` and ``scale``) and one
    around another target of the scene (a negative). Returns ``x``
    ``(N, REFINE_IN_CHANNELS, 16, 16)`` half floats, ``deltas`` ``(N, 4)`` to the target's box,
    ``on`` ``(N,)`` (IoU >= ``on_iou``), ``iou`` ``(N,)`` and ``group`` ``(N,)`` (the pair's index).
    """
    from dvmcli.detect.refine import box_deltas, refine_inputs

    folder = Path(folder)
    rng = np.random.default_rng(seed)
    rows = _scene_pairs(folder)
    by_scene: dict[str, list] = {}
    for r in rows:
        by_scene.setdefault(r["id"].rsplit("-t", 1)[0], []).append(r["bbox"])
    rows = rows[start : start + limit] if limit else rows[start:]
    xs, deltas, on, ious, groups = [], [], [], [], []
    for n, r in enumerate(rows):
        q = _rgb(folder / r["query"])
        ref_img = _rgb(folder / r["ref"])
        cands = []
        if top > 0:
            boxes, feats, _ = det.proposals(q, r.get("prompt"), ref_img, r.get("ref_bbox"))
            if len(boxes):
                cands.append(boxes[np.argsort(-det.rank(feats), kind="stable")[:top]].reshape(-1, 4))
        ref = det.reference_features(ref_img, r.get("ref_bbox"))
        gt = np.asarray(r["bbox"], np.float64)
        cands.append(_jitter(rng, gt, jitters, shift, scale))
        others = [b for b in by_scene[r["id"].rsplit("-t", 1)[0]] if box_iou(b, gt) < 0.1]
        if others:
            cands.append(_jitter(rng, others[rng.integers(len(others))], 1))
        c = np.concatenate(cands)
        h, w = q.shape[:2]
        c[:, [0, 2]] = c[:, [0, 2]].clip(0, w)
        c[:, [1, 3]] = c[:, [1, 3]].clip(0, h)
        c = c[(c[:, 2] - c[:, 0] >= 2) & (c[:, 3] - c[:, 1] >= 2)]
        if not len(c):
            continue
        x, windows = refine_inputs(det, q, c, ref)
        iou = np.array([box_iou(b, gt) for b in c])
        xs.append(x.half())
        deltas.append(torch.from_numpy(box_deltas(c, np.repeat(gt[None], len(c), 0), windows)).float())
        on.append(torch.from_numpy((iou >= on_iou).astype(np.float32)))
        ious.append(torch.from_numpy(iou).float())
        groups.append(torch.full((len(c),), n))
        if progress:
            progress(n + 1, len(rows))
    if not xs:
        raise ValueError(f"{folder}: no scene pair from {start} on to train the refinement head on")
    return {"x": torch.cat(xs), "deltas": torch.cat(deltas), "on": torch.cat(on), "iou": torch.cat(ious),
            "group": torch.cat(groups)}  # fmt: skip


def train_refine_head(items: dict, steps: int, batch: int = 64, lr: float = 1e-3, seed: int = 0,
                      val_share: float = 0.05, progress=None, time_budget_s: float | None = None,
                      init=None, reg_iou: float = 0.1):  # fmt: skip
    """Fit a :class:`~dvmcli.detect.refine.RefineHead` on :func:`refine_items` items.

    The box offsets are learned on candidates at IoU >= ``reg_iou`` with the target (a box on
    a part of it too), the on-target logit on all of them (labels ``items["on"]``).

    Held out: ``val_share`` of the pairs (all their candidates). Each evaluation records the
    losses, the share of on-target candidates at IoU >= 0.5 before and after refinement, their
    mean IoU after, and the on-target classifier's accuracy; the one with the most
    on-target candidates at IoU >= 0.5 after refinement is kept.
    """
    from dvmcli.detect.refine import RefineHead, apply_deltas, refine_loss

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = init or RefineHead()
    groups = items["group"].numpy()
    val, tr = _held_out(rng, groups, val_share)
    X, D, ON, IOU = items["x"], items["deltas"], items["on"], items["iou"]
    REG = IOU >= reg_iou
    opt, sched = _one_cycle(head, lr, steps)
    log: dict = {"train": [], "val": []}

    def evaluate() -> dict:
        head.eval()
        ys = []
        with torch.no_grad():
            for a in range(0, len(val), 256):
                ys.append(head(X[val[a : a + 256]].float()))
        head.train()
        y = torch.cat(ys)
        _, parts = refine_loss(y, D[val], ON[val], REG[val])
        on = ON[val].numpy() > 0.5
        # IoU after: the refined box against the target, both in crop sides around the candidate
        # (the candidate at the origin, the target at its offsets): IoU does not depend on the frame.
        cand = np.zeros((int(on.sum()), 4))
        side = np.ones((len(cand), 3))
        pred = apply_deltas(cand, y[on, :4].double().numpy(), side)
        true = apply_deltas(cand, D[val][on].double().numpy(), side)
        after = np.array([box_iou(a, b) for a, b in zip(pred, true, strict=True)])
        before = IOU[val].numpy()[on]
        acc = float(((y[:, 4] > 0).numpy() == on).mean())
        return {**parts, "hit_before": float((before >= 0.5).mean()),
                "hit_after": float((after >= 0.5).mean()), "iou_after": float(after.mean()),
                "cls_acc": acc}  # fmt: skip

    def draw():
        idx = torch.from_numpy(rng.choice(tr, min(batch, len(tr)), replace=False))
        return X[idx].float(), (D[idx], ON[idx], REG[idx])

    def missed(rec):
        return -rec["hit_after"]

    _fit_head(head, opt, sched, steps, draw, evaluate, missed, log, progress, time_budget_s,
              loss_fn=lambda y, t: refine_loss(y, *t))  # fmt: skip
    log["pairs"] = {"train": len(np.unique(groups[tr])), "val": len(np.unique(groups[val]))}
    return head, log
