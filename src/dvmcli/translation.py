"""Translation of the query object from its box: pinhole back-projection.

``T_q = d_q K_q^-1 [u_q, v_q, 1]^T`` with ``(u_q, v_q)`` the box centre in
pixels. Without depth only the unit direction is known; with the reference
depth ``d_r`` the query depth follows from the box sizes (longer sides) and
the focal lengths: ``d_q = d_r (f_q / f_r) (s_r / s_q)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dvmcli.geometry import backproject, depth_from_box_ratio

__all__ = ["TranslationEstimate", "estimate_translation"]


@dataclass(frozen=True)
class TranslationEstimate:
    direction: np.ndarray  # (3,) unit vector, query camera frame (OpenCV)
    vector: np.ndarray | None  # (3,) T_q in the reference depth's unit, or None
    depth: float | None  # z of T_q, or None without a reference depth
    center_px: tuple[float, float]  # box centre (u, v), query pixels


def _focal(K: np.ndarray) -> float:
    return 0.5 * float(K[0, 0] + K[1, 1])


def _side(box) -> float:
    x0, y0, x1, y1 = box
    return max(x1 - x0, y1 - y0)


def estimate_translation(
    bbox, K_query: np.ndarray, ref_bbox=None, K_ref: np.ndarray | None = None,
    ref_depth: float | None = None,
) -> TranslationEstimate:  # fmt: skip
    """Back-project the centre of ``bbox`` (xyxy, pixels) through ``K_query`` ``(3,3)``.

    ``ref_bbox``, ``K_ref`` and ``ref_depth`` (all needed for a metric result)
    give the depth by the box-size ratio.
    """
    x0, y0, x1, y1 = (float(v) for v in bbox)
    uv = torch.tensor([0.5 * (x0 + x1), 0.5 * (y0 + y1)], dtype=torch.float64)
    Kq = torch.as_tensor(np.asarray(K_query), dtype=torch.float64)
    ray = backproject(uv, Kq).numpy()
    direction = ray / np.linalg.norm(ray)
    vector = depth = None
    if ref_depth is not None and ref_bbox is not None and K_ref is not None:
        depth = float(
            depth_from_box_ratio(ref_depth, _side(ref_bbox), _side(bbox), _focal(K_ref), _focal(K_query))
        )
        vector = ray * depth
    return TranslationEstimate(direction, vector, depth, (float(uv[0]), float(uv[1])))
