"""Class-agnostic box proposals from image segments: Felzenszwalb's graph segmentation and one
step of its merge hierarchy.

The lite detector's proposal and target heads learned where objects are from renders; on real
photos they miss objects that any segmentation finds (its pool held the object in 0.73 of the
temple composites, with these segments 0.88: docs/experiments/detector.md, "Class-agnostic proposal sources").
A segment is a region of similar colour; an object is often one segment or two neighbours, so
every segment's box and every adjacent pair's box is proposed.

Frames: boxes are ``(x0, y0, x1, y1)`` in the pixels of the image given.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["segment_boxes"]


def segment_boxes(image: np.ndarray, scale: float = 100.0, max_side: int = 320, sigma: float = 0.8,
                  min_side: float = 4.0) -> np.ndarray:  # fmt: skip
    """``(N, 4)`` float64 boxes of ``image`` ``(H, W, 3)`` uint8 RGB: each Felzenszwalb segment's and
    each pair of touching segments', deduplicated, in the order segment index then pair.

    ``scale``: Felzenszwalb's, higher gives fewer and larger segments (100 and 300 compared in
    docs/experiments/detector.md); ``max_side``: the image is segmented at most this long on its
    longer side, px (the cost grows with the pixels; objects under about 8 px there are lost);
    ``min_side``: boxes thinner than this, px of ``image``, are dropped.
    """
    from skimage.segmentation import felzenszwalb

    h, w = image.shape[:2]
    s = min(1.0, max_side / max(h, w))
    small = image if s == 1.0 else cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))),
                                              interpolation=cv2.INTER_AREA)  # fmt: skip
    seg = felzenszwalb(small, scale=scale, sigma=sigma, min_size=int(scale / 4) + 5).astype(np.int64)
    n = int(seg.max()) + 1
    flat = seg.ravel()
    ys, xs = np.divmod(np.arange(flat.size), seg.shape[1])
    x0 = np.full(n, np.inf)
    y0 = np.full(n, np.inf)
    x1 = np.zeros(n)
    y1 = np.zeros(n)
    np.minimum.at(x0, flat, xs)
    np.minimum.at(y0, flat, ys)
    np.maximum.at(x1, flat, xs + 1)
    np.maximum.at(y1, flat, ys + 1)
    single = np.stack([x0, y0, x1, y1], 1)
    # Touching pairs (right and down neighbours): one step of the merge hierarchy.
    a = np.concatenate([seg[:, :-1].ravel(), seg[:-1, :].ravel()])
    b = np.concatenate([seg[:, 1:].ravel(), seg[1:, :].ravel()])
    pairs = np.unique(np.sort(np.stack([a, b], 1)[a != b], 1), axis=0)
    merged = np.concatenate([np.minimum(single[pairs[:, 0], :2], single[pairs[:, 1], :2]),
                             np.maximum(single[pairs[:, 0], 2:], single[pairs[:, 1], 2:])], 1)  # fmt: skip
    boxes = np.concatenate([single, merged]) / s
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
    ok = (boxes[:, 2] - boxes[:, 0] >= min_side) & (boxes[:, 3] - boxes[:, 1] >= min_side)
    boxes = boxes[ok]
    _, first = np.unique(np.round(boxes), axis=0, return_index=True)
    return boxes[np.sort(first)]
