"""Segment proposals: Felzenszwalb's segments and their touching pairs as boxes, in the detector's pool."""

from __future__ import annotations

import numpy as np
import pytest

from dvmcli.detect.lite import LiteDetector
from dvmcli.detect.proposals import nms
from dvmcli.detect.ranking import RANK_FEATURES
from dvmcli.detect.segments import segment_boxes
from dvmcli.eval.metrics import box_iou


def _two_squares() -> np.ndarray:
    img = np.full((120, 160, 3), 200, np.uint8)
    img[20:60, 30:70] = (220, 30, 30)  # red square
    img[50:100, 90:140] = (30, 30, 220)  # blue square, not touching the red one
    return img


def test_each_flat_region_is_a_segment_box():
    boxes = segment_boxes(_two_squares(), scale=100, max_side=160)
    for truth in ([30, 20, 70, 60], [90, 50, 140, 100]):
        assert max(box_iou(b, truth) for b in boxes) > 0.95, truth


def test_touching_segments_are_merged_and_boxes_are_in_the_images_pixels():
    img = _two_squares()
    img[20:60, 70:85] = (30, 200, 30)  # a green strip touching the red square's right side
    small = segment_boxes(img, scale=100, max_side=80)  # segmented at half size
    assert small[:, [0, 2]].max() <= 160 and small[:, [1, 3]].max() <= 120
    # red + green as one box (an object of two colours)
    assert max(box_iou(b, [30, 20, 85, 60]) for b in small) > 0.9
    assert len(np.unique(np.round(small), axis=0)) == len(small)  # no duplicates


def test_thin_boxes_are_dropped():
    img = np.full((64, 64, 3), 200, np.uint8)
    img[10:12, 5:60] = 0  # a 2 px line
    assert not any((b[3] - b[1]) < 4 for b in segment_boxes(img, scale=100, min_side=4))


def test_nms_stops_at_the_limit_and_keeps_greedy_order():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (200, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 40, (200, 2))], 1)
    scores = rng.uniform(size=200)
    keep = nms(boxes, scores, 0.5)
    # the greedy definition, box by box
    ref: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if all(box_iou(boxes[i], boxes[j]) <= 0.5 for j in ref):
            ref.append(int(i))
    assert keep == ref and nms(boxes, scores, 0.5, limit=5) == ref[:5]


@pytest.mark.parametrize("k", [0, 6])
def test_segment_boxes_join_the_pool_marked_as_segments(k):
    img = _two_squares()
    ref = img.copy()
    det = LiteDetector(segment_proposals=k)
    boxes, feats, _ = det.proposals(img, None, ref, (30, 20, 70, 60))
    seg = feats[:, RANK_FEATURES.index("segment")]
    assert set(np.unique(seg)) <= {0.0, 1.0} and int(seg.sum()) <= k
    if k:
        assert seg.sum() >= 2 and np.all(seg[-int(seg.sum()) :] == 1)  # after the heads' boxes
    # without a reference no segment is proposed
    _, f2, _ = det.proposals(img, "red", None, None)
    assert f2[:, RANK_FEATURES.index("segment")].sum() == 0


def test_segment_proposals_must_not_be_negative():
    with pytest.raises(ValueError, match="segment_proposals"):
        LiteDetector(segment_proposals=-1)
