"""Metrics: rotation error (geodesic, degrees), translation direction error, box IoU.

Every report carries the identity-rotation baseline (predict ``delta_R = I``)
next to the method, so a prior is never mistaken for skill.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from dvmcli.geometry import geodesic_angle_deg

__all__ = ["box_iou", "rotation_error_deg", "score", "summarise", "symmetric_rotation_error_deg"]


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


def _by_angle(paired: list[tuple[float, float]]) -> dict:
    """Method error per bin of the true rotation angle (the identity's error is the angle)."""
    out = {}
    for lo, hi in zip(ANGLE_BINS[:-1], ANGLE_BINS[1:], strict=True):
        sel = [(a, e) for a, e in paired if lo <= a < hi]
        if sel:
            out[f"{lo:g}-{min(hi, 180):g}"] = {
                "n": len(sel),
                "mean_deg": float(np.mean([e for _, e in sel])),
                "identity_mean_deg": float(np.mean([a for a, _ in sel])),
            }
    return out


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

    ``gts`` rows: ``{"id", "R_delta", "t_query"?, "bbox"?, "object"?, "R_ref"?,
    "R_query"?, "symmetries"?}``. ``symmetric``: ``"ignore"`` (plain error),
    ``"exclude"`` (drop pairs of objects with symmetries) or ``"aware"`` (min over
    symmetries). Results without a matching ground truth are ignored; a ground
    truth without a successful result counts as a failure.
    """
    if symmetric not in ("ignore", "exclude", "aware"):
        raise ValueError(f"unknown symmetric mode {symmetric!r}; valid: aware, exclude, ignore")
    by_id = {str(r["id"]): r for r in results}
    method, identity, identity_scored, tdir, ious, timings = [], [], [], [], [], []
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
        if g.get("t_query") is not None:
            tdir.append(direction_error_deg(r["translation"]["direction"], g["t_query"]))
        if g.get("bbox") is not None and r.get("bbox", {}).get("source") != "given":
            ious.append(box_iou(r["bbox"]["xyxy"], g["bbox"]))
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
        "detection": (
            {
                "n": len(ious),
                "mean_iou": float(np.mean(ious)),
                "hit_rate@0.5": float(np.mean(np.asarray(ious) >= 0.5)),
            }
            if ious
            else None
        ),
        "per_object": {k: summarise(v) for k, v in sorted(per_obj.items())},
        "by_true_angle": _by_angle(paired),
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
