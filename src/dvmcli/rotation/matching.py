"""Classical baseline: local features, essential matrix with RANSAC (OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np

from dvmcli.rotation import ROTATIONS, RotationEstimate

__all__ = ["FeatureMatching"]

MIN_INLIERS = 8  # below this the essential matrix is not determined


@ROTATIONS.register("matching")
class FeatureMatching:
    """SIFT (or ORB) matches on the two crops, essential matrix + RANSAC, recoverPose."""

    name = "matching"
    weights_name = None
    sha256 = None

    def __init__(
        self,
        features: str = "sift",
        input_size: int = 384,
        ratio: float = 0.8,
        ransac_px: float = 1.5,
        seed: int = 0,
        **_: object,
    ) -> None:
        if features not in ("sift", "orb"):
            raise ValueError(f"unknown features {features!r}; valid names: orb, sift")
        self.features = features
        self.input_size = input_size  # crop side, pixels
        self.ratio = ratio  # Lowe's ratio test threshold
        self.ransac_px = ransac_px  # RANSAC inlier threshold, crop pixels
        self.seed = seed  # OpenCV's RNG seed, so results are reproducible

    def _detect(self, gray: np.ndarray):
        if self.features == "sift":
            # A low contrast threshold: object crops are small and often weakly textured.
            det = cv2.SIFT_create(nfeatures=2000, contrastThreshold=0.01)
        else:
            det = cv2.ORB_create(nfeatures=3000)
        return det.detectAndCompute(gray, None)

    def __call__(self, ref_crop, query_crop, K_ref, K_query) -> RotationEstimate:
        identity = np.eye(3)
        g1 = cv2.cvtColor(ref_crop, cv2.COLOR_RGB2GRAY)
        g2 = cv2.cvtColor(query_crop, cv2.COLOR_RGB2GRAY)
        k1, d1 = self._detect(g1)
        k2, d2 = self._detect(g2)
        if d1 is None or d2 is None or len(k1) < MIN_INLIERS or len(k2) < MIN_INLIERS:
            return RotationEstimate(identity, 0.0, ("too few features to match; rotation unknown",))
        norm = cv2.NORM_L2 if self.features == "sift" else cv2.NORM_HAMMING
        knn = cv2.BFMatcher(norm).knnMatch(d1, d2, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if len(good) < MIN_INLIERS:
            return RotationEstimate(identity, 0.0, (f"only {len(good)} feature matches; rotation unknown",))
        p1 = np.float64([k1[m.queryIdx].pt for m in good]) + 0.5  # OpenCV centres -> corner origin
        p2 = np.float64([k2[m.trainIdx].pt for m in good]) + 0.5
        # Normalised coordinates let the two crops have different intrinsics.
        n1 = cv2.undistortPoints(p1[:, None], K_ref, None)[:, 0]
        n2 = cv2.undistortPoints(p2[:, None], K_query, None)[:, 0]
        f = 0.5 * (K_ref[0, 0] + K_query[0, 0])
        cv2.setRNGSeed(self.seed)
        try:
            E, mask = cv2.findEssentialMat(
                n1, n2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=self.ransac_px / f
            )
            if E is None or E.shape != (3, 3) or mask is None:
                raise cv2.error("no essential matrix")
            n_in, R, _, _ = cv2.recoverPose(E, n1, n2, np.eye(3), mask=mask.copy())
        except cv2.error:
            # Degenerate configurations (planar, tiny motion) make the solver fail.
            return RotationEstimate(identity, 0.0, ("essential matrix estimation failed; rotation unknown",))
        inliers = int(mask.sum())
        if inliers < MIN_INLIERS or not np.all(np.isfinite(R)):
            return RotationEstimate(identity, 0.0, (f"only {inliers} RANSAC inliers; rotation unknown",))
        # Inlier share times a saturating count: 100 consistent matches is plenty.
        conf = float(np.clip(inliers / len(good), 0, 1) * min(1.0, n_in / 100.0))
        warns = ("few RANSAC inliers; rotation unreliable",) if n_in < 20 else ()
        return RotationEstimate(np.asarray(R, dtype=np.float64), conf, warns)
