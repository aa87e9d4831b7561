"""The lite detector's last look: its best candidates re-scored by keypoint matches to the reference.

After the second stage, the best ``LiteConfig.match_check`` candidates are matched to the
reference box (:func:`dvmcli.detect.keymatch.match_counts`), their outlines compared with its
outline, both fused into their scores (:func:`dvmcli.detect.keymatch.fuse_matches`), and every
score calibrated on one scale (:func:`dvmcli.detect.keymatch.calibrate`).

Its functions take the :class:`~dvmcli.detect.lite.LiteDetector` whose parts they run as ``det``.
"""

from __future__ import annotations

import numpy as np

from dvmcli.detect.keymatch import box_features, calibrate, fuse_matches, match_counts, shape_similarities
from dvmcli.detect.reference import reference_features
from dvmcli.detect.second_stage import reference_outline

__all__ = ["last_look"]


def last_look(det, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
                p: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The best ``LiteConfig.match_check`` candidates re-scored by their keypoint matches to the
    reference (:mod:`dvmcli.detect.keymatch`). Returns the probabilities ``(N,)`` with those
    fused, all of them calibrated (:func:`~dvmcli.detect.keymatch.calibrate`), and the new
    order: the re-scored ones first, then the rest as before."""
    k = min(det.config.match_check, len(order))
    if not k:
        return p, order
    ref = reference_features(det, reference, reference_box)
    if ref.keypoints is None:
        ref.keypoints = box_features(det.extractor, reference, np.asarray([ref.box]))[0]
    top = order[:k]
    p = p.copy()
    counts = match_counts(det.extractor, ref.keypoints, image, boxes[top])
    outline = reference_outline(det, reference, reference_box)
    p[top] = fuse_matches(p[top], counts, shape=shape_similarities(outline, image, boxes[top]))
    # Calibrated once for every candidate (monotone): the reported scores keep one scale.
    return calibrate(p), np.concatenate([top[np.argsort(-p[top], kind="stable")], order[k:]])
