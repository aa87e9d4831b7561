"""Relative rotation from 2-D correspondences: essential matrix or pure rotation, robustly.

Two models compete. The essential matrix (5-point LO-RANSAC in poselib, or
OpenCV's USAC-MAGSAC) holds whenever the views have parallax; a pure rotation
``b_q ~ R b_r`` of the viewing rays holds when the camera moved little against
the object's distance (the same image twice, a zoom, a turn on the spot),
where the essential matrix is undetermined and its rotation arbitrary. The
rotation model wins when it explains nearly as many matches as the essential
matrix (:data:`ROTATION_MODEL_SHARE`), like ORB-SLAM's homography-or-
fundamental choice.

Frames: points are pixels of the two images (origin at the top-left pixel
corner) with intrinsics ``K_ref``, ``K_query``; the returned ``R`` maps
reference-camera coordinates to query-camera coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

__all__ = ["ROTATION_MODEL_SHARE", "SOLVERS", "TwoViewRotation", "rays", "solve_rotation"]

SOLVERS = ("poselib", "opencv")
MIN_MATCHES = 8  # the 5-point solver needs 5; RANSAC needs a margin to tell inliers
ROTATION_MODEL_SHARE = 0.8  # pure rotation wins if it keeps this share of the essential matrix's inliers
MIN_RANSAC_ITERATIONS = 300  # poselib's LO-RANSAC floor (its default is 1,000)


@dataclass(frozen=True)
class TwoViewRotation:
    """What the solver found."""

    R: np.ndarray  # (3,3) float64, reference camera -> query camera
    inliers: np.ndarray  # (M,) bool, the chosen model's inliers among the matches
    model: str  # "essential" or "rotation"
    n_essential: int  # inliers of the essential matrix (0 if it failed)
    n_rotation: int  # inliers of the pure-rotation model

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def rays(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` -> unit viewing rays ``(N, 3)`` in the camera frame."""
    h = np.concatenate([np.asarray(p, np.float64), np.ones((len(p), 1))], axis=1)
    r = h @ np.linalg.inv(K).T
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def _kabsch_rays(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Rotation ``R`` minimising ``sum |b1 - R b0|^2`` over unit rays (no centring: rays share the origin).

    ``(..., N, 3)`` rays -> ``(..., 3, 3)``, so a batch of RANSAC hypotheses is solved at once.
    (The torch twin for point sets is :func:`dvmcli.geometry.weighted_procrustes`.)
    """
    U, _, Vt = np.linalg.svd(np.swapaxes(b1, -1, -2) @ b0)
    U[..., :, 2] *= np.sign(np.linalg.det(U @ Vt))[..., None]  # reflection fix: U diag(1, 1, d) Vt
    return U @ Vt


def _ray_error_px(R: np.ndarray, b0: np.ndarray, b1: np.ndarray, f: float) -> np.ndarray:
    """Angle between ``R b0`` and ``b1``, as pixels at focal ``f``."""
    c = np.clip(np.sum((b0 @ R.T) * b1, axis=1), -1.0, 1.0)
    return np.arccos(c) * f


@lru_cache(maxsize=256)
def _pair_picks(n: int, seed: int) -> np.ndarray:
    """The 2-point samples of :func:`_fit_rotation` for ``n`` matches: ``(h, 2)`` indices, read-only.

    They depend only on ``n`` and the seed, and drawing them one by one cost as much as
    solving and scoring every hypothesis (~2 ms a pair), so each count's draw is kept.
    """
    rng = np.random.default_rng(seed)
    picks = np.array([rng.choice(n, 2, replace=False) for _ in range(min(200, n * (n - 1) // 2))])
    picks.setflags(write=False)
    return picks


def _fit_rotation(b0, b1, f, thr_px, seed) -> tuple[np.ndarray, np.ndarray]:
    """Pure rotation by 2-point RANSAC on rays, then Kabsch on the inliers (twice).

    The hypotheses are solved and scored in one batch (the first with the most
    inliers wins, as a loop over them would pick).
    """
    n = len(b0)
    best, best_in = np.eye(3), np.zeros(n, bool)
    picks = _pair_picks(n, int(seed))
    if len(picks):
        Rs = _kabsch_rays(b0[picks], b1[picks])  # (h, 3, 3)
        cos = np.clip(np.einsum("hij,nj,ni->hn", Rs, b0, b1), -1.0, 1.0)
        counts = (np.arccos(cos) * f < thr_px).sum(1)
        k = int(np.argmax(counts))
        if counts[k] > 0:
            best = Rs[k]
            best_in = _ray_error_px(best, b0, b1, f) < thr_px
    for _ in range(2):
        if best_in.sum() < 2:
            break
        best = _kabsch_rays(b0[best_in], b1[best_in])
        best_in = _ray_error_px(best, b0, b1, f) < thr_px
    return best, best_in


def _essential_poselib(p0, p1, K0, K1, thr_px, seed):
    import poselib

    def cam(K):
        return {"model": "PINHOLE", "width": 0, "height": 0,
                "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}  # fmt: skip

    # poselib's default floor of 1,000 iterations is most of its time (18 ms on 350 matches, 6.9 at
    # 300); its adaptive stopping (success probability 0.9999, 3x the trials) decides above the floor.
    # On the validation sets 100 and 300 scored alike (temple 35.3 deg against 34.8 at 1,000, fox
    # 18.7 either way); 300 keeps a margin for harder pairs.
    opts = {"max_epipolar_error": float(thr_px), "seed": int(seed), "min_iterations": MIN_RANSAC_ITERATIONS}
    pose, info = poselib.estimate_relative_pose(p0, p1, cam(K0), cam(K1), opts, {})
    inl = np.asarray(info.get("inliers", []), dtype=bool)
    if inl.shape != (len(p0),) or not inl.any():
        return None
    return np.asarray(pose.R, np.float64), inl


def _essential_opencv(p0, p1, K0, K1, thr_px, seed):
    n0 = cv2.undistortPoints(p0[:, None], K0, None)[:, 0]
    n1 = cv2.undistortPoints(p1[:, None], K1, None)[:, 0]
    f = 0.5 * (K0[0, 0] + K1[0, 0])
    cv2.setRNGSeed(int(seed))
    try:
        E, mask = cv2.findEssentialMat(
            n0, n1, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.9999, threshold=thr_px / f, maxIters=10000
        )
        if E is None or E.shape != (3, 3) or mask is None:
            return None
        _, R, _, mask2 = cv2.recoverPose(E, n0, n1, np.eye(3), mask=mask.copy())
    except cv2.error:
        return None  # degenerate configurations (too few points, no motion) make it fail
    inl = (mask.ravel() > 0) & (mask2.ravel() > 0)
    return (np.asarray(R, np.float64), inl) if inl.any() else None


def solve_rotation(
    p_ref: np.ndarray,
    p_query: np.ndarray,
    K_ref: np.ndarray,
    K_query: np.ndarray,
    solver: str = "poselib",
    threshold_px: float = 1.0,
    seed: int = 0,
) -> TwoViewRotation | None:
    """Relative rotation from matched pixels ``(M, 2)`` of the two images; None if nothing fits.

    Args:
        solver: "poselib" (LO-RANSAC + Cauchy refinement) or "opencv" (USAC-MAGSAC, recoverPose).
        threshold_px: inlier threshold in pixels (epipolar distance; ray angle for the rotation model).
        seed: RANSAC seed, so results are reproducible.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown two-view solver {solver!r}; valid names: {', '.join(SOLVERS)}")
    p0 = np.ascontiguousarray(p_ref, np.float64)
    p1 = np.ascontiguousarray(p_query, np.float64)
    if len(p0) < MIN_MATCHES:
        return None
    f = 0.5 * (K_ref[0, 0] + K_query[0, 0])
    b0, b1 = rays(p0, K_ref), rays(p1, K_query)
    R_rot, in_rot = _fit_rotation(b0, b1, f, 2.0 * threshold_px, seed)
    ess = (_essential_poselib if solver == "poselib" else _essential_opencv)(p0, p1, K_ref, K_query,
                                                                             threshold_px, seed)  # fmt: skip
    n_rot = int(in_rot.sum())
    n_ess = 0 if ess is None else int(ess[1].sum())
    if ess is None or n_rot >= ROTATION_MODEL_SHARE * n_ess:
        if n_rot < MIN_MATCHES:
            return None
        return TwoViewRotation(R_rot, in_rot, "rotation", n_ess, n_rot)
    return TwoViewRotation(ess[0], ess[1], "essential", n_ess, n_rot)
