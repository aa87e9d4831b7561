"""The lite detector's second stage: its best proposals looked at again, closer.

The first stage's order is first adjusted by each box's outline likeness to the reference's
(:func:`prescreen`); the best ``LiteConfig.second_stage`` boxes are then refined on zoomed crops
(:func:`dvmcli.detect.refine.refine`), checked by the verifier, and their scores fused
(:func:`dvmcli.detect.refine.fuse`). Frames: boxes ``(x0, y0, x1, y1)`` in query pixels.

Its functions take the :class:`~dvmcli.detect.lite.LiteDetector` whose parts they run as ``det``.
"""

from __future__ import annotations

import numpy as np

from dvmcli.detect.keymatch import shape_descriptor, shape_similarities
from dvmcli.detect.reference import reference_features
from dvmcli.detect.refine import fuse, logit, refine
from dvmcli.detect.verify import verify_similarity

__all__ = ["prescreen", "reference_outline", "refine_best", "second_stage"]


def refine_best(det, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
                order: np.ndarray, k: int | None = None):  # fmt: skip
    """The refinement head on the best ``k`` proposals (default ``LiteConfig.second_stage``).

    ``boxes`` ``(N, 4)`` image px, ``order`` their ranking, best first. Returns the indices
    refined ``(k,)``, their refined boxes ``(k, 4)``, on-target probabilities ``(k,)`` and
    the verifier's cosines ``(k,)`` (None without a verifier); None
    where ``k`` is 0 or the weights lack the refinement, appearance or target head.
    """

    k = det.config.second_stage if k is None else k
    if not k or not det.has_second_stage or not len(order):
        return None
    top = order[:k]
    ref = reference_features(det, reference, reference_box)
    refined, p_on = refine(det, det.refiner, image, boxes[top], ref, det.config.second_stage_passes)
    sim = None
    if det.verifier is not None:
        sim = verify_similarity(det.verifier, reference, reference_box, image, refined)
    return top, refined, p_on, sim


def reference_outline(det, reference: np.ndarray, reference_box) -> np.ndarray:
    """The reference box's :func:`~dvmcli.detect.keymatch.shape_descriptor`, computed once per
    reference (the pre-screen and the last look both read it)."""
    ref = reference_features(det, reference, reference_box)
    if ref.shape is None:
        ref.shape = shape_descriptor(reference, ref.box)
    return ref.shape


def prescreen(det, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
              p: np.ndarray, order: np.ndarray) -> np.ndarray:  # fmt: skip
    """The order ``(N,)`` in which the second stage takes the proposals: by the first stage's
    logit plus ``LiteConfig.outline_prescreen`` times each box's outline cosine beyond the
    median. ``boxes`` ``(N, 4)`` image px, ``p`` ``(N,)`` the first stage's probabilities;
    ``order`` comes back unchanged where the pre-screen or the second stage is off."""
    w, k = det.config.outline_prescreen, det.config.second_stage
    if not (w and k and det.has_second_stage) or len(order) <= k:
        return order  # nothing to choose: no second stage, or it takes every proposal
    cos = shape_similarities(reference_outline(det, reference, reference_box), image, boxes)
    z = logit(p) + w * (cos - float(np.median(cos)))
    return np.argsort(-z, kind="stable")


def second_stage(det, image: np.ndarray, reference: np.ndarray, reference_box,
                 boxes: np.ndarray, p: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, ...]:  # fmt: skip
    """The refinement head on the best ``LiteConfig.second_stage`` proposals (image px), the
    first ``LiteConfig.second_stage_first`` of them before the rest, which are skipped where
    one of the first reaches ``LiteConfig.second_stage_sure``.

    Returns the boxes with those refined, their probabilities (fused, :func:`dvmcli.detect.refine.fuse`,
    for the refined ones) and the new order: the refined ones first, by fused probability, then
    the rest as before. Unchanged where the stage is off or the weights have no refinement head.
    """

    k, first = det.config.second_stage, det.config.second_stage_first
    two_steps = 0 < first < min(k, len(order))
    best = refine_best(det, image, reference, reference_box, boxes, order, first if two_steps else k)
    if best is None:
        return boxes, p, order
    top, refined, p_on, sim = best
    fused = fuse(det.fusion, p[top], p_on, sim)
    if two_steps and fused.max() < det.config.second_stage_sure:
        # Each box is refined and fused on its own, so the rest join the first ones unchanged.
        more = refine_best(det, image, reference, reference_box, boxes, order[first:], k - first)
        top, refined = np.concatenate([top, more[0]]), np.concatenate([refined, more[1]])
        fused = np.concatenate([fused, fuse(det.fusion, p[more[0]], more[2], more[3])])
    n = len(top)
    boxes, p = boxes.copy(), p.copy()
    boxes[top] = refined
    p[top] = fused
    return boxes, p, np.concatenate([top[np.argsort(-p[top], kind="stable")], order[n:]])
