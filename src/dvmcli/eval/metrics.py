"""Metrics: rotation error (geodesic, degrees), translation direction error, box IoU.

Every report carries the identity-rotation baseline (predict ``delta_R = I``)
next to the method, so a prior is never mistaken for skill.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from dvmcli.geometry import geodesic_angle_deg

__all__ = [
    "ANGLE_BIN_NAMES", "box_iou", "by_angle", "ranked_boxes", "rotation_error_deg", "score", "summarise",
    "symmetric_rotation_error_deg",
]  # fmt: skip


def rotation_error_deg(R_pred, R_gt) -> float:
    """Geodesic angle between two rotations, degrees (stable for small angles)."""
    A = torch.as_tensor(np.asarray(R_pred, dtype=np.float64))
    B = torch.as_tensor(np.asarray(R_gt, dtype=np.float64))
    return float(geodesic_angle_deg(A, B))


def symmetric_rotation_error_deg(dR_pred, R_ref, R_query, symmetries) -> float:
    """Smallest error over the object's symmetries ``S`` (object frame): any
    ``R_q S R_r^T`` is a correct relative rotation."""
    R_ref, R_query = np.asarray(R_ref, float), np.asarray(R_query, float)
    return min(rotation_error_deg(dR_pred, R_query @ np.asarray(S, float) @ R_ref.T) for S in symmetries)


def direction_error_deg(d_pred, t_gt) -> float:
    a, b = np.asarray(d_pred, float), np.asarray(t_gt, float)
    c = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def box_iou(a, b) -> float:
    """IoU of two xyxy boxes."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def summarise(errors) -> dict:
    """Mean, median, Acc@15 and Acc@30 of rotation errors in degrees."""
    e = np.asarray(list(errors), dtype=float)
    if e.size == 0:
        return {"n": 0, "mean_deg": None, "median_deg": None, "acc15": None, "acc30": None}
    return {
        "n": int(e.size),
        "mean_deg": float(e.mean()),
        "median_deg": float(np.median(e)),
        "acc15": float((e < 15).mean()),
        "acc30": float((e < 30).mean()),
    }


ANGLE_BINS = (0, 30, 60, 90, 120, 180.001)  # degrees of the true relative rotation


# Labels of ANGLE_BINS, in order ("0-30", ..., "120-180").
ANGLE_BIN_NAMES = tuple(
    f"{lo:g}-{min(hi, 180):g}" for lo, hi in zip(ANGLE_BINS[:-1], ANGLE_BINS[1:], strict=True)
)


def by_angle(paired: list[tuple[float, float]]) -> dict:
    """Method error per bin of the true rotation angle, ``{(true angle, error)}`` in degrees
    (the identity's error is the angle); bins without pairs are left out."""
    out = {}
    for name, lo, hi in zip(ANGLE_BIN_NAMES, ANGLE_BINS[:-1], ANGLE_BINS[1:], strict=True):
        sel = [(a, e) for a, e in paired if lo <= a < hi]
        if sel:
            out[name] = {
                "n": len(sel),
                "mean_deg": float(np.mean([e for _, e in sel])),
                "median_deg": float(np.median([e for _, e in sel])),
                "identity_mean_deg": float(np.mean([a for a, _ in sel])),
            }
    return out


RECALL_AT = (1, 5, 10)  # recall@k of the detector's ranked boxes
# By the true box's longer side in pixels, and by the share of the object hidden.
SIZE_BINS = (("<48", 0.0, 48.0), ("48-96", 48.0, 96.0), (">96", 96.0, math.inf))
OCCLUSION_BINS = (("0-0.3", 0.0, 0.3), ("0.3-0.7", 0.3, 0.7), (">0.7", 0.7, 1.01))


def ranked_boxes(bbox: dict) -> list[list[float]]:
    """A result's boxes best first: the answer, then its other ``proposals`` (ranked by the
    detector), without repeating the answer."""
    top = [float(v) for v in bbox["xyxy"]]
    rest = [[float(v) for v in p["xyxy"]] for p in bbox.get("proposals", ())]
    return [top] + [b for b in rest if not np.allclose(b, top)]


SCORE_BINS = (0.0, 0.1, 0.25, 0.5, 0.75, 1.01)  # of bbox.score, for its reliability table


def auroc(scores, positive) -> float | None:
    """Area under the ROC curve of ``scores`` for telling ``positive`` from the rest (ties count
    half; the Mann-Whitney U statistic); None without both classes."""
    from scipy.stats import rankdata

    s, y = np.asarray(scores, float), np.asarray(positive, bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if not n1 or not n0:
        return None
    ranks = rankdata(s)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _score_report(scores: list[float], hits: list[bool]) -> dict:
    """Does ``bbox.score`` say when the box is wrong? The AUROC of hit against miss, and the hit
    rate in bins of the score (a calibrated score has a hit rate inside its bin)."""
    s, h = np.asarray(scores, float), np.asarray(hits, bool)
    bins = {}
    for lo, hi in zip(SCORE_BINS[:-1], SCORE_BINS[1:], strict=True):
        sel = (s >= lo) & (s < hi)
        if sel.any():
            bins[f"{lo:g}-{min(hi, 1):g}"] = {"n": int(sel.sum()), "hit_rate": float(h[sel].mean())}
    return {"auroc_hit": auroc(s, h), "by_score": bins}


def _detection_report(rows: list[dict]) -> dict | None:
    """Hit rate, mean IoU, recall@k and the translation direction error of detected boxes,
    over all pairs and by the true box's size and, where the ground truth gives it, by
    occlusion. ``rows``: ``{"ious": [IoU of each ranked box], "size", "occlusion", "tdir"}``."""
    if not rows:
        return None

    def summary(sel: list[dict]) -> dict:
        out = {
            "n": len(sel),
            "mean_iou": float(np.mean([r["ious"][0] for r in sel])),
            "hit_rate@0.5": float(np.mean([r["ious"][0] >= 0.5 for r in sel])),
        }
        for k in RECALL_AT:
            out[f"recall@{k}"] = float(np.mean([max(r["ious"][:k]) >= 0.5 for r in sel]))
        t = [r["tdir"] for r in sel if r["tdir"] is not None]
        out["translation_direction_deg"] = float(np.mean(t)) if t else None
        return out

    rep = summary(rows)
    rep["score"] = _score_report([r["score"] for r in rows], [r["ious"][0] >= 0.5 for r in rows])
    rep["by_size_px"] = {name: summary(sel) for name, lo, hi in SIZE_BINS
                         if (sel := [r for r in rows if lo <= r["size"] < hi])}  # fmt: skip
    occ = [r for r in rows if r["occlusion"] is not None]
    if occ:
        rep["by_occlusion"] = {name: summary(sel) for name, lo, hi in OCCLUSION_BINS
                               if (sel := [r for r in occ if lo <= r["occlusion"] < hi])}  # fmt: skip
    return rep


def _confidence_report(confs: list[float], errors: list[float]) -> dict | None:
    """Does confidence predict error? Spearman correlation (negative is good) and
    the error of the most confident half against the least confident half."""
    if len(errors) < 4 or len(set(confs)) < 2:
        return None
    from scipy.stats import spearmanr

    c, e = np.asarray(confs), np.asarray(errors)
    order = np.argsort(-c, kind="stable")
    half = len(e) // 2
    rho = spearmanr(c, e)
    return {
        "spearman_conf_vs_error": float(rho.statistic),
        "p_value": float(rho.pvalue),
        "most_confident_half": summarise(e[order[:half]]),
        "least_confident_half": summarise(e[order[half:]]),
    }


def score(results: list[dict], gts: list[dict], symmetric: str = "ignore") -> dict:
    """Score result records against ground-truth records (matched by ``id``).

    ``gts`` rows: ``{"id", "R_delta", "t_query"?, "bbox"?, "occlusion"?, "object"?, "R_ref"?,
    "R_query"?, "symmetries"?}`` (``occlusion``: the share of the object hidden, in [0, 1]).
    Detected boxes (any but ``given``) are scored by :func:`_detection_report`.
    ``symmetric``: ``"ignore"`` (plain error), ``"exclude"`` (drop pairs of objects with
    symmetries) or ``"aware"`` (min over symmetries). Results without a matching ground
    truth are ignored; a ground truth without a successful result counts as a failure.
    """
    if symmetric not in ("ignore", "exclude", "aware"):
        raise ValueError(f"unknown symmetric mode {symmetric!r}; valid: aware, exclude, ignore")
    by_id = {str(r["id"]): r for r in results}
    method, identity, identity_scored, tdir, boxes, timings = [], [], [], [], [], []
    paired: list[tuple[float, float]] = []  # (true angle, method error) per scored pair
    confs: list[float] = []
    per_obj: dict[str, list[float]] = {}
    failures: list[dict] = []
    excluded = 0
    for g in gts:
        gid = str(g["id"])
        syms = g.get("symmetries")
        if symmetric == "exclude" and syms:
            excluded += 1
            continue
        R_gt = np.asarray(g["R_delta"], float)
        use_sym = symmetric == "aware" and syms and "R_ref" in g and "R_query" in g
        r = by_id.get(gid)

        def err(R, g=g, R_gt=R_gt, use_sym=use_sym, syms=syms):
            if use_sym:
                return symmetric_rotation_error_deg(R, g["R_ref"], g["R_query"], syms)
            return rotation_error_deg(R, R_gt)

        identity.append(err(np.eye(3)))
        if r is None or r.get("error"):
            failures.append({"id": gid, "error": (r or {}).get("error", "no result")})
            continue
        e = err(r["rotation"]["matrix"])
        method.append(e)
        identity_scored.append(identity[-1])
        paired.append((rotation_error_deg(R_gt, np.eye(3)), e))
        confs.append(float(r.get("confidence", 0.0)))
        per_obj.setdefault(str(g.get("object", "all")), []).append(e)
        t_err = None
        if g.get("t_query") is not None:
            t_err = direction_error_deg(r["translation"]["direction"], g["t_query"])
            tdir.append(t_err)
        if g.get("bbox") is not None and r.get("bbox", {}).get("source") != "given":
            gb = [float(v) for v in g["bbox"]]
            boxes.append({"ious": [box_iou(b, gb) for b in ranked_boxes(r["bbox"])],
                          "size": max(gb[2] - gb[0], gb[3] - gb[1]), "occlusion": g.get("occlusion"),
                          "tdir": t_err, "score": float(r["bbox"].get("score", 0.0))})  # fmt: skip
        if "timings_ms" in r:
            timings.append(r["timings_ms"])
    rep = {
        "method": summarise(method),
        "identity_baseline": summarise(identity),
        # The identity on the pairs the method answered: the like-for-like comparison when some failed.
        "identity_on_scored": summarise(identity_scored),
        "failures": len(failures),
        "failed_ids": failures[:50],
        "excluded_symmetric": excluded,
        "translation_direction_deg": summarise(tdir) if tdir else None,
        "detection": _detection_report(boxes),
        "per_object": {k: summarise(v) for k, v in sorted(per_obj.items())},
        "by_true_angle": by_angle(paired),
        "confidence": _confidence_report(confs, method),
        "errors_deg": method,
        "identity_errors_deg": identity,
    }
    if timings:
        rep["timings_ms"] = {
            k: {
                "mean": float(np.mean([t[k] for t in timings])),
                "median": float(np.median([t[k] for t in timings])),
            }
            for k in ("detect", "rotation", "total")
        }
    return rep
