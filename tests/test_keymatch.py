"""The lite detector's keypoint check: mutual matches to the reference, the fusion, the batched XFeat."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dvmcli.crop import crop_square
from dvmcli.detect.keymatch import (
    MATCH_CONTEXT,
    MATCH_FUSION,
    SHAPE_BINS,
    SHAPE_CELLS,
    SHAPE_SIZE,
    MatchFusion,
    calibrate,
    consistent_count,
    fuse_matches,
    match_counts,
    mutual_count,
    shape_descriptor,
    shape_descriptors,
    shape_similarities,
)
from dvmcli.detect.lite import LiteConfig, LiteDetector
from dvmcli.errors import InputError
from dvmcli.features import get_extractor
from dvmcli.features.base import Features
from tests.test_features import needs_wheels, textured


def _feats(desc: torch.Tensor) -> Features:
    n = len(desc)
    return Features(np.zeros((n, 2)), desc, np.ones(n, np.float32), (8, 8), "test")


def test_mutual_count_by_hand():
    d0 = _feats(torch.eye(4)[:3])  # three unit rows
    d1 = torch.eye(4)[[2, 0, 1, 3]]  # the same rows permuted, plus one nobody matches
    assert mutual_count(d0, _feats(d1)) == 3
    tilted = d1.clone()
    # cos 0.70 to row 2
    tilted[0] = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 0.7, 0.714]), dim=0)
    assert mutual_count(d0, _feats(tilted)) == 2  # below the 0.8 floor
    assert mutual_count(d0, _feats(tilted), min_similarity=0.6) == 3
    assert mutual_count(d0, _feats(torch.zeros(0, 4))) == 0


def _points(xy: np.ndarray, desc: torch.Tensor) -> Features:
    return Features(np.asarray(xy, np.float64), desc, np.ones(len(desc), np.float32), (256, 256), "test")


def test_consistent_count_keeps_the_matches_one_affine_map_explains():
    rng = np.random.default_rng(3)
    n = 40
    gen = torch.Generator().manual_seed(0)
    desc = torch.nn.functional.normalize(torch.randn(n, 16, generator=gen), dim=1)
    xy = rng.uniform(20, 230, size=(n, 2))
    A = np.array([[0.8, 0.3, 12.0], [-0.2, 1.1, -5.0]])
    moved = xy @ A[:, :2].T + A[:, 2]
    assert consistent_count(_points(xy, desc), _points(moved, desc)) == n  # every match fits
    scattered = moved.copy()
    scattered[:15] = rng.uniform(20, 230, size=(15, 2))  # far from where the map puts them
    far = np.linalg.norm(scattered[:15] - moved[:15], axis=1) > 8.0
    got = consistent_count(_points(xy, desc), _points(scattered, desc))
    assert got == n - int(far.sum())
    assert got == consistent_count(_points(xy, desc), _points(scattered, desc))  # seeded: repeatable
    # Random layouts: a handful by chance at most, though every descriptor matches.
    assert consistent_count(_points(xy, desc), _points(rng.uniform(20, 230, size=(n, 2)), desc)) < 10
    assert consistent_count(_points(xy[:3], desc[:3]), _points(moved[:3], desc[:3])) == 0  # too few
    assert consistent_count(_points(xy, desc), _points(np.zeros((0, 2)), desc[:0])) == 0


def test_fusion_raises_only_counts_beyond_the_median():
    p = np.array([0.6, 0.4, 0.5, 0.3])
    alike = fuse_matches(p, np.array([20, 20, 18, 20]))
    np.testing.assert_allclose(alike, p, atol=1e-9)  # none matches beyond the median
    clear = fuse_matches(p, np.array([10, 60, 10, 9]))
    np.testing.assert_allclose(clear[[0, 2, 3]], p[[0, 2, 3]], atol=1e-9)
    # 60 - 1 * 10 = 50 matches beyond: 1.5 * 5 logits on top of logit(0.4)
    assert MATCH_FUSION.median_factor == 1.0
    z = np.log(0.4 / 0.6) + MATCH_FUSION.weight * 5.0
    assert clear[1] == pytest.approx(1 / (1 + np.exp(-z)))
    assert np.argmax(clear) == 1
    more = fuse_matches(p, np.array([10, 80, 10, 9]))
    assert more[1] > clear[1]
    # With the factor at 2, 60 - 2 * 10 = 40 beyond.
    twice = fuse_matches(p, np.array([10, 60, 10, 9]), MatchFusion(median_factor=2.0))
    assert twice[1] == pytest.approx(1 / (1 + np.exp(-(np.log(0.4 / 0.6) + MATCH_FUSION.weight * 4.0))))
    off = fuse_matches(p, np.array([10, 60, 10, 9]), MatchFusion(weight=0.0))
    np.testing.assert_allclose(off, p, atol=1e-9)
    assert fuse_matches(np.zeros(0), np.zeros(0)).shape == (0,)


def _outline(vertical: bool, size: int = 200) -> np.ndarray:
    """A grey canvas with a dark bar, tall (``vertical``) or wide, centred in the box (50, 50, 150, 150)."""
    image = np.full((size, size, 3), 200, np.uint8)
    if vertical:
        image[60:140, 90:110] = 30
    else:
        image[90:110, 60:140] = 30
    return image


def test_shape_descriptor_is_a_unit_histogram_of_edge_orientations():
    box = (50.0, 50.0, 150.0, 150.0)
    tall, wide = shape_descriptor(_outline(True), box), shape_descriptor(_outline(False), box)
    assert tall.shape == (SHAPE_CELLS * SHAPE_CELLS * SHAPE_BINS,)
    assert np.linalg.norm(tall) == pytest.approx(1.0) and tall.min() >= 0
    # The same outline twice as large in its box's square reads the same; turned by 90 deg, not.
    big = np.asarray(np.kron(_outline(True), np.ones((2, 2, 1))), np.uint8)
    assert float(shape_descriptor(big, (100.0, 100.0, 300.0, 300.0)) @ tall) > 0.9
    assert float(wide @ tall) < 0.5
    # A tall bar's long sides have horizontal gradients (the bin at 0 deg), a wide one's vertical (90).
    assert np.argmax(tall.reshape(-1, SHAPE_BINS).sum(0)) == 0
    assert np.argmax(wide.reshape(-1, SHAPE_BINS).sum(0)) == SHAPE_BINS // 2
    assert not shape_descriptor(np.full((200, 200, 3), 90, np.uint8), box).any()  # no edges
    sims = shape_similarities(tall, _outline(True), np.array([box, [50, 50, 50, 150], [0, 0, 40, 40]]))
    assert sims[0] == pytest.approx(1.0) and sims[1] == 0.0 and sims[2] < 0.9


def _descriptor_by_arctan2(image: np.ndarray, box) -> np.ndarray:
    """shape_descriptor's definition, one crop at a time, orientations from np.arctan2."""
    import cv2

    grey = crop_square(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), box, SHAPE_SIZE, MATCH_CONTEXT)[0]
    grey = grey.astype(np.float32)
    gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)
    angle = np.mod(np.arctan2(gy.astype(np.float64), gx), np.pi)
    b = np.minimum((angle * SHAPE_BINS / np.pi).astype(np.int64), SHAPE_BINS - 1)
    cell = np.arange(SHAPE_SIZE) * SHAPE_CELLS // SHAPE_SIZE
    hist = np.zeros((SHAPE_CELLS, SHAPE_CELLS, SHAPE_BINS))
    rows, cols = np.meshgrid(cell, cell, indexing="ij")
    np.add.at(hist, (rows, cols, b), np.hypot(gx, gy))
    hist = np.sqrt(hist.ravel())
    return hist / np.linalg.norm(hist)


def test_batched_outlines_equal_each_box_by_the_definition():
    rng = np.random.default_rng(3)
    image = (rng.random((120, 160, 3)) * 255).astype(np.uint8)
    # Boxes inside, across the border and outside the image, shrunk and enlarged to 64 px.
    boxes = np.array(
        [[10, 10, 60, 50], [-20, 30, 40, 90], [100, 70, 170, 130], [70, 20, 78, 28], [200, 5, 230, 40]], float
    )
    batch = shape_descriptors(image, boxes)
    assert batch.shape == (5, SHAPE_CELLS * SHAPE_CELLS * SHAPE_BINS)
    for box, row in zip(boxes[:4], batch[:4], strict=True):
        # A gradient exactly on a bin edge may fall either side of it under arctan2's rounding.
        assert float(row @ _descriptor_by_arctan2(image, box)) > 1 - 1e-6
        np.testing.assert_array_equal(row, shape_descriptor(image, box))
    assert not batch[4].any()  # all padding: no gradients
    assert shape_descriptors(image, np.zeros((0, 4))).shape == (0, batch.shape[1])


def test_calibration_rescales_the_logit_and_keeps_the_order():
    p = np.array([0.9, 0.5, 0.2, 0.99])
    q = calibrate(p)
    z = MATCH_FUSION.calibration_scale * np.log(p / (1 - p)) + MATCH_FUSION.calibration_bias
    np.testing.assert_allclose(q, 1 / (1 + np.exp(-z)), atol=1e-12)
    assert np.argsort(q).tolist() == np.argsort(p).tolist()
    assert q[0] < p[0] and q[3] < p[3]  # the fused scores ran high: confident ones come down
    same = MatchFusion(calibration_scale=1.0, calibration_bias=0.0)
    np.testing.assert_allclose(calibrate(p, same), p, atol=1e-9)
    assert calibrate(np.zeros(0)).shape == (0,)


def test_fusion_adds_the_shape_cosine_to_the_logit():
    p, n = np.array([0.6, 0.4, 0.5]), np.array([12, 11, 12])  # none beyond the median
    shape = np.array([0.2, 0.5, 0.3])
    fused = fuse_matches(p, n, shape=shape)
    z = np.log(p / (1 - p)) + MATCH_FUSION.shape_weight * (shape - 0.3)  # beyond their median
    np.testing.assert_allclose(fused, 1 / (1 + np.exp(-z)), atol=1e-12)
    assert np.argmax(fused) == 1
    assert fused[2] == pytest.approx(p[2])  # the median candidate keeps its score
    # The same outline everywhere raises nothing: the scores stay calibrated.
    np.testing.assert_allclose(fuse_matches(p, n, shape=np.full(3, 0.8)), p, atol=1e-12)
    np.testing.assert_allclose(fuse_matches(p, n, MatchFusion(shape_weight=0.0), shape=shape), p, atol=1e-12)
    np.testing.assert_allclose(fuse_matches(p, n), p, atol=1e-12)  # without shapes: the counts alone


@needs_wheels
def test_xfeats_batch_gives_each_images_own_features():
    ex = get_extractor("xfeat", max_keypoints=128)
    crops = np.stack([textured(128, seed=s) for s in range(3)])
    batch = ex.batch(crops, 64)
    assert len(batch) == 3
    for crop, f in zip(crops, batch, strict=True):
        one = ex(crop).strongest(64)
        assert len(f) == 64
        np.testing.assert_allclose(np.sort(f.keypoints, axis=0), np.sort(one.keypoints, axis=0), atol=1e-4)
    with pytest.raises(InputError, match="expected"):
        ex.batch(crops[0])
    with pytest.raises(InputError, match="smaller than 16"):
        ex.batch(np.zeros((2, 8, 8, 3), np.uint8))


def _scene(rng):
    """A 320x240 canvas of one texture with a 64 px patch of another at (200, 100): the object."""
    canvas = textured(320, seed=11)[:240].copy()
    obj = textured(64, seed=5)
    canvas[100:164, 200:264] = obj
    return canvas, obj, (200.0, 100.0, 264.0, 164.0)


@needs_wheels
def test_the_reference_matches_its_own_box_and_a_near_copy_shares_the_count(rng):
    ex = get_extractor("xfeat")
    image, obj, box = _scene(rng)
    ref = np.zeros((128, 128, 3), np.uint8)
    ref[32:96, 32:96] = obj
    from dvmcli.detect.keymatch import box_features

    ref_feat = box_features(ex, ref, np.array([[32.0, 32.0, 96.0, 96.0]]))[0]
    boxes = np.array([[20, 20, 84, 84], box, [201, 100, 265, 164], [100, 150, 164, 214]], float)
    n = match_counts(ex, ref_feat, image, boxes)
    assert n[1] > 3 * max(n[0], n[3]), n
    assert n[2] == n[1]  # IoU 0.97 with box 1: its count, not a crop of its own
    flat = match_counts(ex, ref_feat, image, np.array([[50, 50, 50, 90], box], float))
    assert flat[0] == 0 and flat[1] == n[1]  # a box without area is no crop
    assert len(match_counts(ex, ref_feat, image, np.zeros((0, 4)))) == 0


@needs_wheels
def test_the_detectors_last_look_puts_the_matching_box_first(rng):
    image, obj, box = _scene(rng)
    ref = np.zeros((128, 128, 3), np.uint8)
    ref[32:96, 32:96] = obj
    det = LiteDetector()
    boxes = np.array([[20, 20, 84, 84], box, [100, 150, 164, 214]], float)
    p, order = np.array([0.6, 0.3, 0.5]), np.array([0, 2, 1])
    p2, order2 = det.match_stage(image, ref, (32, 32, 96, 96), boxes, p, order)
    assert order2[0] == 1 and p2[1] > 0.6
    # The others match no more than the median: only their outlines' cosines move them.
    shape = shape_similarities(shape_descriptor(ref, (32, 32, 96, 96)), image, boxes)
    z = np.log(p[[0, 2]] / (1 - p[[0, 2]])) + MATCH_FUSION.shape_weight * (shape[[0, 2]] - np.median(shape))
    np.testing.assert_allclose(p2[[0, 2]], calibrate(1 / (1 + np.exp(-z))), atol=1e-9)
    off = LiteDetector(match_check=0)
    p3, order3 = off.match_stage(image, ref, (32, 32, 96, 96), boxes, p, order)
    assert order3.tolist() == order.tolist() and p3.tolist() == p.tolist()


def test_match_check_is_validated():
    with pytest.raises(ValueError, match="match_check must be >= 0"):
        LiteConfig(match_check=-1)


@needs_wheels
def test_match_check_reaches_the_detector_from_the_cli(tmp_path):
    import json

    from click.testing import CliRunner

    from dvmcli.api import Estimator
    from dvmcli.cli import cli
    from tests.conftest import EXAMPLES

    est = Estimator.from_pretrained(detector_match_check=0)
    assert est.detectors.built["lite"].config.match_check == 0
    duck = EXAMPLES / "duck"
    for extra in ([], ["--match-check", "0"]):
        out = tmp_path / f"r{len(extra)}.json"
        args = ["estimate", str(duck / "ref.png"), str(duck / "query.png"), "-o", str(out), *extra]
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 0, r.output
        assert json.loads(out.read_text())["bbox"]["source"] in ("detector", "full-image")


def test_orientation_bins_are_the_unsigned_angles_bins():
    from dvmcli.detect.keymatch import _orientation_bins

    rng = np.random.default_rng(0)
    gx, gy = (rng.integers(-1000, 1001, 20_000).astype(np.float32) for _ in range(2))
    want = np.minimum(((np.arctan2(gy, gx) % np.pi) * (9 / np.pi)).astype(np.int64), 8)
    got = _orientation_bins(gx, gy, 9)
    moving = (gx != 0) | (gy != 0)
    assert got.dtype == np.int64 and got.min() >= 0 and got.max() <= 8
    # Only a gradient within rounding of a bin's edge may fall on its other side.
    assert (got != want)[moving].mean() < 1e-3
    axes = np.array([[5, 0], [-5, 0], [0, 5], [0, -5], [3, 3], [-3, -3]], np.float32)
    np.testing.assert_array_equal(_orientation_bins(axes[:, 0], axes[:, 1], 9), [0, 0, 4, 4, 2, 2])
