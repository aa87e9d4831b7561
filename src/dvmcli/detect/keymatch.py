"""The lite detector's last look: which candidate shares the reference's keypoints.

The first two stages identify the object by what it looks like overall (averaged
XFeat cells, learned embeddings of a small crop, colour), and on real-looking
scenes they confuse it with things of its colour and size: on the temple
composites the right box was among the ten reported in 0.617 of the queries but
first in 0.367. Local features see the object's own details. So the best
candidates and the reference box are each cut out square (:data:`MATCH_CONTEXT`
times the longer side) at :data:`MATCH_SIZE` px, the XFeat network the detector
already holds gives each crop its best :data:`MATCH_KEYPOINTS` keypoints (all
crops in one batch), and the mutual nearest neighbours at a cosine of at least
:data:`MATCH_SIMILARITY` between the reference's descriptors and a candidate's
that one 2D affine map explains (RANSAC, :data:`MATCH_INLIER_PX`) are counted:
a look-alike's matches scatter, the object's keep their layout. Beside the count,
each crop's outline is compared with the reference's: :func:`shape_descriptor`,
histograms of gradient orientation over a 4 x 4 grid of a small grey crop (Dalal
and Triggs' HOG, without blocks), tells a look-alike of the object's colour and
texture from the object by its edges, which keypoints on a small or weakly
textured object rarely see. The count and the descriptors' cosine join the
candidate's score in a logistic fusion (:data:`MATCH_FUSION`), which re-ranks
them; :func:`calibrate` then maps every score to the probability of a hit.

Frames: boxes ``(x0, y0, x1, y1)`` in pixels of the image given, origin at the
top-left corner of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dvmcli.crop import crop_square
from dvmcli.detect.refine import logit
from dvmcli.eval.metrics import box_iou
from dvmcli.features.base import Features
from dvmcli.features.matchers import MutualNearestNeighbour

__all__ = [
    "MATCH_CONTEXT",
    "MATCH_FUSION",
    "MATCH_INLIER_PX",
    "MATCH_KEYPOINTS",
    "MATCH_SIMILARITY",
    "MATCH_SIZE",
    "MatchFusion",
    "affine_inliers",
    "box_features",
    "calibrate",
    "consistent_count",
    "fuse_matches",
    "match_counts",
    "mutual_count",
    "shape_descriptor",
    "shape_descriptors",
    "shape_similarities",
]

# Crop side, context and keypoints per crop, chosen on the temple composites and the tabletop
# scenes (docs/experiments/detector.md, "Keypoint matches to the reference"): 192 px found fewer
# targets; 320 px, a context of 1.0 and 512 keypoints no more than these.
MATCH_SIZE = 256  # px
MATCH_CONTEXT = 1.25  # crop side / the box's longer side: a rim of background, as the reference has
MATCH_KEYPOINTS = 256
MATCH_SIMILARITY = 0.8  # cosine floor of a mutual nearest neighbour (0.7 and 0.85 ranked no better)
# RANSAC's inlier distance for the affine map between the reference's crop and a candidate's, px of
# the MATCH_SIZE crops (about 4% of the object's side there). Counting the matches an affine map
# explains instead of all mutual matches put the top box on the object in more of the temple
# composites (docs/experiments/detector.md, "Matches that keep their layout"); a similarity (4 degrees of
# freedom), a homography and a fundamental matrix were no better.
MATCH_INLIER_PX = 8.0
# A candidate overlapping an earlier one more than this shares its count instead of a crop of its own
# (the ten reported candidates hold near-copies: a proposal and its refined box). At 0.7 the ten
# need 6.7 crops on the temple composites, 8.7 at 0.9, and found as many targets on them and on our
# synth scenes; at 0.6 (6.0 crops) one composite in 60 was lost.
DUPLICATE_IOU = 0.7
# The shape descriptor's crop side, grid and orientation bins (unsigned, over 180 deg): on the temple
# composites 4 x 4 cells found more targets than 1 x 1 or 2 x 2, and a context of 1.25 more than 1.0.
SHAPE_SIZE = 64  # px
SHAPE_CELLS = 4
SHAPE_BINS = 9


@dataclass(frozen=True)
class MatchFusion:
    """How a candidate's keypoint matches raise its score: ``sigmoid(logit(score) + weight *
    max(0, matches - median_factor * median) / 10)``, the median over the candidates checked
    (matches: those that keep their layout, :func:`consistent_count`).

    Only matches beyond the other candidates' count: a candidate that matches the reference
    more than the rest of the scene. On our synth scenes a third of the distractors wear a
    target's very texture, so many candidates match it alike and the median absorbs them; a plain
    weight on the count (or its log) there cost the studio scenes 0.03-0.08 of their hit rate for
    at most two more composites in 60 (docs/experiments/detector.md, "Keypoint matches to the reference").
    """

    weight: float = 1.5  # logit per 10 matches beyond the threshold
    # Matches up to this times the candidates' median count raise nothing. Counting all mutual
    # matches it was 2 (a look-alike's random matches lifted the median); the affine inliers of
    # look-alikes are few, and 1 found the most targets on the temple composites without costing
    # the synth scenes (docs/experiments/detector.md, "Matches that keep their layout").
    median_factor: float = 1.0
    # Logit per unit of a candidate's shape cosine to the reference (:func:`shape_descriptor`) beyond
    # the candidates' median cosine: the median, not zero, keeps the scores calibrated (the cosines
    # run 0.5-0.9 on every candidate, and counted from zero they lifted every score to about 1, so the
    # misdetection warning never fired); the candidates' order is the same either way. 0: off. On five
    # temple composite sets 0, 5, 7.5, 10 and 20 put the top box on the object in 0.620, 0.647, 0.650,
    # 0.653 and 0.690 of the queries (mean), on 200 tabletop scenes in 0.525, 0.520, 0.525, 0.520 and
    # 0.505, on 200 studio scenes in 0.805, 0.810, 0.805, 0.790 and 0.785: 7.5 is the most that
    # costs the synth scenes nothing.
    shape_weight: float = 7.5
    # The last step, :func:`calibrate`: every candidate's probability becomes ``sigmoid(scale *
    # logit(p) + bias)``, a logistic fit of the top box's hit (IoU >= 0.5) on its fused logit over
    # held-out scenes (300 composites of training-split objects pasted into photos like the temple
    # composites, 200 tabletop and 200 studio scenes of the training split). The fused scores ran
    # high: on the temple composites a mean top score of 0.84-0.91 against a hit rate of 0.63-0.68,
    # so the misdetection warning (below 0.5) fired on 0-0.21 of the misses; calibrated, on
    # 0.11-0.32 of them (and on 0-0.07 of the hits). The order, and so every hit, is unchanged.
    calibration_scale: float = 0.684
    calibration_bias: float = -0.325


MATCH_FUSION = MatchFusion()


def box_features(
    extractor,
    image: np.ndarray,
    boxes: np.ndarray,
    size: int = MATCH_SIZE,
    context: float = MATCH_CONTEXT,
    keypoints: int = MATCH_KEYPOINTS,
) -> list[Features]:
    """XFeat features of each box's square crop (crop pixels), one per box of ``boxes`` ``(B, 4)``.

    ``extractor`` is an :class:`dvmcli.features.extractors.XFeatExtractor`; the crops run as one batch.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not len(boxes):
        return []
    crops = np.stack([crop_square(image, b, size, context)[0] for b in boxes])
    return extractor.batch(crops, keypoints)


def mutual_count(f0: Features, f1: Features, min_similarity: float = MATCH_SIMILARITY) -> int:
    """Mutual nearest neighbours between the unit descriptors of ``f0`` and ``f1`` at cosine at
    least ``min_similarity`` (the matchers' :class:`MutualNearestNeighbour`, no ratio test)."""
    return len(MutualNearestNeighbour(ratio=1.0, min_similarity=min_similarity)(f0, f1))


def consistent_count(f0: Features, f1: Features, min_similarity: float = MATCH_SIMILARITY,
                     inlier_px: float = MATCH_INLIER_PX) -> int:  # fmt: skip
    """The :func:`mutual_count` matches that one 2D affine map from ``f0``'s keypoints to ``f1``'s
    explains within ``inlier_px`` (OpenCV's RANSAC, which seeds its own generator: the same
    inputs give the same count). Fewer than 4 matches count 0: three fix any affine map."""
    m = MutualNearestNeighbour(ratio=1.0, min_similarity=min_similarity)(f0, f1)
    return affine_inliers(f0.keypoints[m.idx0], f1.keypoints[m.idx1], inlier_px)


def affine_inliers(a: np.ndarray, b: np.ndarray, inlier_px: float = MATCH_INLIER_PX) -> int:
    """How many of the matched points ``a`` -> ``b`` ``(N, 2)`` px one 2D affine map explains within
    ``inlier_px`` (OpenCV's RANSAC, which seeds its own generator: the same inputs give the same
    count); fewer than 4 matches count 0: three fix any affine map."""
    if len(a) < 4:
        return 0
    a, b = np.ascontiguousarray(a, np.float32), np.ascontiguousarray(b, np.float32)
    _, inliers = cv2.estimateAffine2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=float(inlier_px))
    return 0 if inliers is None else int(inliers.sum())


def match_counts(
    extractor,
    reference: Features,
    image: np.ndarray,
    boxes: np.ndarray,
    duplicate_iou: float = DUPLICATE_IOU,
) -> np.ndarray:
    """Matches ``(B,)`` between the reference's features and each box of ``boxes`` ``(B, 4)`` that
    keep their layout (:func:`consistent_count`; a box overlapping an earlier one more than
    ``duplicate_iou`` takes its count; a box without area, 0)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    own: list[int] = []  # indices of the boxes cropped
    same = np.arange(len(boxes))
    flat = ~((boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]))
    for i in range(len(boxes)):
        if flat[i]:
            continue
        for j in own:
            if box_iou(boxes[i], boxes[j]) > duplicate_iou:
                same[i] = j
                break
        else:
            own.append(i)
    feats = box_features(extractor, image, boxes[own])
    counts = dict(zip(own, (consistent_count(reference, f) for f in feats), strict=True))
    return np.array([0 if flat[i] else counts[int(j)] for i, j in enumerate(same)], np.int64)


def _orientation_bins(gx: np.ndarray, gy: np.ndarray, bins: int) -> np.ndarray:
    """Each gradient's unsigned orientation bin, ``floor((atan2(gy, gx) mod pi) * bins / pi)``, by
    sign tests against the bins' edges: several times faster than ``arctan2`` on a crop. Same
    shape as ``gx``, int64 in ``[0, bins)``; a zero gradient lands anywhere (it weighs nothing)."""
    # Folded into the upper half-plane: the angle mod pi, in [0, pi).
    flip = (gy < 0) | ((gy == 0) & (gx < 0))
    fx, fy = np.where(flip, -gx, gx), np.where(flip, -gy, gy)
    out = np.zeros(gx.shape, np.int64)
    for j in range(1, bins):
        t = j * np.pi / bins
        out += fy * np.float32(np.cos(t)) >= fx * np.float32(np.sin(t))  # the angle is at least t
    return out


def shape_descriptor(image: np.ndarray, box, size: int = SHAPE_SIZE, cells: int = SHAPE_CELLS,
                     bins: int = SHAPE_BINS, context: float = MATCH_CONTEXT) -> np.ndarray:  # fmt: skip
    """``(cells * cells * bins,)`` unit vector: the square crop of ``box`` (``context`` times its
    longer side, image px) at ``size`` px in grey, its Sobel gradients' unsigned orientations
    binned over a ``cells`` x ``cells`` grid, weighted by magnitude, square-rooted (a Hellinger
    kernel: a few strong edges do not drown the rest). All zeros for a crop without gradients."""
    return shape_descriptors(image, np.asarray(box, np.float64).reshape(1, 4), size, cells, bins, context)[0]


def shape_descriptors(image: np.ndarray, boxes: np.ndarray, size: int = SHAPE_SIZE, cells: int = SHAPE_CELLS,
                      bins: int = SHAPE_BINS, context: float = MATCH_CONTEXT) -> np.ndarray:  # fmt: skip
    """:func:`shape_descriptor` of each box of ``boxes`` ``(B, 4)``: ``(B, cells * cells * bins)``.

    The crops (of the image in grey) and their gradients are made one by one; the orientations
    and histograms of all of them together (at 64 px the per-crop numpy calls cost more than their
    arithmetic)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    dim = cells * cells * bins
    if not len(boxes):
        return np.zeros((0, dim))
    # Grey first, then the crops: a third of the values to resample. Against converting each colour
    # crop, 9% of the crops' pixels move by one or two grey levels (rounding); through dvm eval the
    # composites' and tabletop scenes' hit rates stayed, the studio scenes' 0.832 -> 0.835
    # (docs/experiments/detector.md, "The same detector in less time").
    image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    grey = [crop_square(image, b, size, context)[0].astype(np.float32) for b in boxes]
    gx = np.stack([cv2.Sobel(g, cv2.CV_32F, 1, 0) for g in grey])
    gy = np.stack([cv2.Sobel(g, cv2.CV_32F, 0, 1) for g in grey])
    cell = (np.arange(size) * cells // size).astype(np.int64)
    index = (cell[:, None] * cells + cell[None, :]) * bins + _orientation_bins(gx, gy, bins)
    index += (np.arange(len(boxes), dtype=np.int64) * dim)[:, None, None]  # each crop its own bins
    hist = np.sqrt(
        np.bincount(index.ravel(), weights=np.hypot(gx, gy).ravel(), minlength=len(boxes) * dim)
    ).reshape(len(boxes), dim)
    norm = np.linalg.norm(hist, axis=1, keepdims=True)
    return np.divide(hist, norm, out=np.zeros_like(hist), where=norm > 0)


def shape_similarities(reference: np.ndarray, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Cosines ``(B,)`` between the reference's :func:`shape_descriptor` ``(D,)`` and each box's
    of ``boxes`` ``(B, 4)`` in ``image`` (0 for a box without area)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    solid = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    out = np.zeros(len(boxes))
    if solid.any():
        # A product and a sum, not a BLAS matmul: OpenBLAS's threads would spin against torch's.
        out[solid] = (shape_descriptors(image, boxes[solid]) * np.asarray(reference, np.float64)).sum(1)
    return out


def fuse_matches(score: np.ndarray, matches: np.ndarray, fusion: MatchFusion = MATCH_FUSION,
                 shape: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """:class:`MatchFusion`'s probability ``(N,)`` from the candidates' scores ``(N,)`` in [0, 1],
    match counts ``(N,)`` and, where given, their shape cosines ``(N,)`` (:func:`shape_similarities`;
    each adds ``shape_weight`` times its excess over their median, which may be negative)."""
    p = np.clip(np.asarray(score, np.float64), 1e-6, 1 - 1e-6)
    n = np.asarray(matches, np.float64)
    if not len(n):
        return p
    excess = np.maximum(0.0, n - fusion.median_factor * float(np.median(n))) / 10.0
    z = logit(p) + fusion.weight * excess
    if shape is not None:
        cos = np.asarray(shape, np.float64)
        z = z + fusion.shape_weight * (cos - float(np.median(cos)))
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))


def calibrate(score: np.ndarray, fusion: MatchFusion = MATCH_FUSION) -> np.ndarray:
    """``(N,)`` probabilities: ``sigmoid(calibration_scale * logit(score) + calibration_bias)`` of
    ``score`` ``(N,)`` in [0, 1] (:class:`MatchFusion`); monotone, so the order stays."""
    z = fusion.calibration_scale * logit(score) + fusion.calibration_bias
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
