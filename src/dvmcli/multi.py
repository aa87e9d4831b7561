"""One query against several references with known rotations: each pair's query rotation, averaged."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch

from dvmcli.errors import InputError
from dvmcli.geometry import average_rotations_6d, average_rotations_chordal, geodesic_angle_deg
from dvmcli.inputs import read_image
from dvmcli.pose import ImageLike, PoseResult, Reference

__all__ = ["estimate_multi"]


def estimate_multi(
    est,
    refs: list[Reference],
    query: ImageLike,
    *,
    prompt: str | None = None,
    K: Any = None,
    bbox: Any = None,
    id: str = "pair",
    average: str = "6d",
) -> PoseResult:
    """Pose of the query from several references with known rotations.

    Each reference ``k`` gives ``R_q^k = delta_R_k R_r^k``; these are averaged
    (``average="6d"``: the paper's mean of 6D representations, weighted by
    confidence; ``"chordal"``: the chordal L2 mean). The result's ``delta_R``
    is relative to the first reference, ``delta_R = R_q R_r1^T``.
    """
    if not refs:
        raise InputError("no reference given")
    if average not in ("6d", "chordal"):
        raise ValueError(f"unknown rotation average {average!r}; valid: 6d, chordal")
    if any(r.rotation is None for r in refs):
        raise InputError("several references need each reference's rotation (--ref-rotation per reference)")
    q_img, q_name = read_image(query, "query")  # read once, not once per reference
    parts = [
        est(r.image, q_img, prompt=prompt, K=K, K_ref=r.K, bbox=bbox, ref_bbox=r.bbox,
             ref_rotation=r.rotation, ref_depth=r.depth, id=id)
        for r in refs
    ]  # fmt: skip
    parts = [replace(p, query=q_name) for p in parts]
    if len(parts) == 1:
        return parts[0]
    Rq = torch.as_tensor(np.stack([p.query_rotation for p in parts]), dtype=torch.float64)
    w = torch.tensor([max(p.confidence, 1e-3) for p in parts], dtype=torch.float64)
    mean = (average_rotations_6d if average == "6d" else average_rotations_chordal)(Rq, w).numpy()
    first = parts[0]
    spread = float(geodesic_angle_deg(Rq, torch.as_tensor(mean).expand_as(Rq)).max())
    warnings = [*first.warnings, f"query rotation averaged over {len(parts)} references ({average} mean)"]
    if spread > 45:
        warnings.append(f"references disagree by up to {spread:.0f} deg; rotation unreliable")
    timings = {k: sum(p.timings_ms[k] for p in parts) for k in first.timings_ms}
    return replace(
        first,
        delta_R=mean @ first.ref_rotation.T,
        query_rotation=mean,
        confidence=float(np.mean([p.confidence for p in parts])) * (0.5 if spread > 45 else 1.0),
        timings_ms=timings,
        warnings=tuple(warnings),
    )
