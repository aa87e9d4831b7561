"""Feature matches lifted into the voxel network's frame and solved with its WCV step.

The matcher's 2-D correspondences say which pixels show the same surface
point; the voxel network says how deep the surface lies behind each pixel
(its objectness along the token's depth column). Together they give 3-D
voxel-frame correspondences, which join the Weighted Closest Voxel solve as
extra weighted matches. Where the two-view solver has too few matches for an
essential matrix, three consistent lifted matches still fix a rotation, and
the network's own soft assignment keeps the solve stable where they do not.

Frames: voxel coordinates as :func:`dvmcli.train.data.voxel_points` defines
them for a square network crop of ``S`` px on an ``n^3`` grid: ``x, y`` from
the pixel, scaled so token centres land on the ``[-1, 1]`` voxel centres;
``z`` depth (``-1`` nearest the camera, voxel ``d = 0``). Rotations map
reference-crop voxel coordinates to query-crop ones (the network's
``rotation``); :class:`dvmcli.rotation.dvmnet.DVMNetRotation` maps them back
to the real cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dvmcli.geometry import special_procrustes, weighted_procrustes

__all__ = ["LiftConfig", "front_depth", "lift_pixels", "lifted_inliers", "solve_with_matches"]


@dataclass(frozen=True)
class LiftConfig:
    """How matches join the WCV solve (chosen on a synth validation split, 400 pairs)."""

    inlier_voxels: float = 0.15  # 3-D RANSAC inlier radius, voxel-frame units (the grid spans [-1, 1])
    iterations: int = 200  # 3-point RANSAC hypotheses (plus the network's own rotation)
    match_weight: float = 1.0  # total weight of the inlier matches, as a share of the WCV weights' sum
    min_inliers: int = 3  # fewer consistent lifted matches: the network's rotation stands alone
    seed: int = 0  # RANSAC seed, so results are reproducible

    def __post_init__(self) -> None:
        if not self.inlier_voxels > 0:
            raise ValueError(f"inlier_voxels must be > 0, got {self.inlier_voxels}")
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers must be >= 3 (a rotation needs 3 points), got {self.min_inliers}")
        if not self.match_weight >= 0:
            raise ValueError(f"match_weight must be >= 0, got {self.match_weight}")
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")


def front_depth(occupancy: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Expected depth of the first surface along each token column.

    ``occupancy``: ``(n^3,)`` objectness logits, voxel ``i = d n^2 + h n + w``.
    The front surface is where a ray from the camera first meets an occupied
    voxel: voxel ``d`` is hit with probability ``p_d prod_{k<d} (1 - p_k)``.
    Returns ``z`` ``(n^2,)`` in [-1, 1] (token ``h n + w``) and the hit
    probability ``(n^2,)`` (how surely the ray meets the object at all).
    """
    p = 1.0 / (1.0 + np.exp(-np.asarray(occupancy, np.float64).reshape(n, n, n)))  # (d, h, w)
    miss = np.cumprod(np.concatenate([np.ones((1, n, n)), 1.0 - p[:-1]], axis=0), axis=0)
    hit = miss * p
    z = np.linspace(-1.0, 1.0, n)[:, None, None]
    mass = hit.sum(0)
    zf = (hit * z).sum(0) / np.maximum(mass, 1e-6)
    return zf.reshape(-1), mass.reshape(-1)


def lift_pixels(uv: np.ndarray, occupancy: np.ndarray, size: int, n: int) -> np.ndarray:
    """Crop pixels ``(M, 2)`` (corner origin, ``size`` px crop) -> voxel coordinates ``(M, 3)``,
    at the front-surface depth of the token each pixel falls in."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    k = n / (n - 1)
    half = size / 2
    xy = (uv - half) / half * k
    col = np.clip((uv / size * n).astype(np.int64), 0, n - 1)
    zf, _ = front_depth(occupancy, n)
    return np.concatenate([xy, zf[col[:, 1] * n + col[:, 0]][:, None]], axis=1)


def _rotation_from_H(H: np.ndarray) -> np.ndarray:
    """The WCV step's rotation for a cross-covariance ``H = sum x y^T`` ``(3, 3)``: the closest
    rotation to ``H^T`` (``R x ~ y``), reflection fixed (:func:`dvmcli.geometry.special_procrustes`)."""
    return special_procrustes(torch.from_numpy(np.ascontiguousarray(H.T, np.float64))).numpy()


def lifted_inliers(a: np.ndarray, b: np.ndarray, R_prior: np.ndarray, cfg: LiftConfig) -> np.ndarray:
    """Matches ``a -> b`` ``(M, 3)`` consistent with one rotation: ``(M,)`` bool.

    3-point RANSAC, with the network's rotation ``R_prior`` as one more
    hypothesis, so that matches which agree with the network win ties. The
    translation of each hypothesis is the median residual (robust to the
    outliers it is meant to find).
    """
    M = len(a)
    hyps = np.asarray(R_prior, np.float64)[None]
    if M >= 3 and cfg.iterations:
        rng = np.random.default_rng(cfg.seed)
        idx = np.stack([rng.choice(M, 3, replace=False) for _ in range(cfg.iterations)])  # (I, 3)
        # All 3-point Kabsch solves in one batch (centred on each triple's means).
        R3, _ = weighted_procrustes(torch.from_numpy(a[idx]), torch.from_numpy(b[idx]), center="unweighted")
        hyps = np.concatenate([hyps, R3.numpy()])
    r = b[None] - a[None] @ hyps.transpose(0, 2, 1)  # (H, M, 3) residuals of every hypothesis
    inl = np.linalg.norm(r - np.median(r, axis=1, keepdims=True), axis=2) < cfg.inlier_voxels
    return inl[int(np.argmax(inl.sum(1)))]  # the first hypothesis with the most inliers, as before


def solve_with_matches(
    H: np.ndarray, weight_sum: float, a: np.ndarray, b: np.ndarray, inliers: np.ndarray, cfg: LiftConfig
) -> np.ndarray:
    """The WCV rotation ``(3, 3)`` with the inlier matches added to its cross-covariance.

    ``H`` ``(3, 3)``: the network's weighted cross-covariance (``out["H"]``),
    whose voxel weights sum to ``weight_sum``. The inliers of ``a -> b``
    share ``cfg.match_weight * weight_sum`` equally, centred on their own
    means. Maps reference-crop voxel coordinates to query-crop ones.
    """
    a, b = a[inliers], b[inliers]
    w = cfg.match_weight * float(weight_sum) / len(a)
    H_m = w * (a - a.mean(0)).T @ (b - b.mean(0))
    return _rotation_from_H(np.asarray(H, np.float64) + H_m)
