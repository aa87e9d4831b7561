from __future__ import annotations

import cv2
import numpy as np
import pytest

from dvmcli.crop import CropParams, crop_square, square_box


def test_square_box_scales_longer_side():
    x0, y0, side = square_box((10, 20, 50, 40), 1.15)
    assert side == pytest.approx(40 * 1.15)
    assert x0 + side / 2 == pytest.approx(30) and y0 + side / 2 == pytest.approx(30)
    with pytest.raises(ValueError, match="no area"):
        square_box((5, 5, 5, 9))


def test_maps_are_inverse_and_K_is_consistent():
    p = CropParams(x0=-12.5, y0=30.0, side=200.0, size=128)
    uv = np.array([[0.0, 0.0], [100.0, 77.7], [-3.0, 400.0]])
    np.testing.assert_allclose(p.to_image(p.to_crop(uv)), uv)
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    X = np.array([0.1, -0.2, 2.0])
    full = K @ X
    crop = p.crop_K(K) @ X
    np.testing.assert_allclose(p.to_crop(full[:2] / full[2]), crop[:2] / crop[2])
    np.testing.assert_allclose(
        p.box_to_image(p.to_crop(np.array([[1.0, 2.0], [3.0, 4.0]])).reshape(4)), [1, 2, 3, 4]
    )


@pytest.mark.parametrize(
    "box,size", [((40, 30, 80, 90), 128), ((40, 30, 80, 90), 32), ((0, 10, 200, 190), 64)]
)
def test_crop_content_lands_where_the_map_says(box, size):
    img = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(img, (60, 55), 4, (255, 255, 255), -1)  # centre at pixel centre (60.5, 55.5)
    crop, p = crop_square(img, box, size)
    assert crop.shape == (size, size, 3) and crop.dtype == np.uint8
    g = crop[..., 0].astype(float)
    assert g.sum() > 0
    ys, xs = np.mgrid[0:size, 0:size]
    centroid = np.array([(xs * g).sum() / g.sum() + 0.5, (ys * g).sum() / g.sum() + 0.5])
    np.testing.assert_allclose(
        centroid, p.to_crop(np.array([60.5, 55.5])), atol=0.35 * max(1, 1 / p.scale) + 0.3
    )


def test_crop_pads_outside_the_image():
    img = np.full((50, 50, 3), 200, np.uint8)
    crop, p = crop_square(img, (-20, -20, 10, 10), 40, pad_value=0)
    assert crop[0, 0].tolist() == [0, 0, 0]  # outside: padding
    inside = p.to_crop(np.array([5.0, 5.0])).astype(int)
    assert crop[inside[1], inside[0]].tolist() == [200, 200, 200]


def test_crop_grayscale_and_elongated():
    img = np.random.default_rng(0).integers(0, 255, (20, 900), dtype=np.uint8)
    crop, p = crop_square(img, (0, 0, 900, 20), 64)
    assert crop.shape == (64, 64)


@pytest.mark.parametrize("size", [24, 200])  # shrinking (area path) and enlarging (linear path)
@pytest.mark.parametrize("channels", [0, 3])
def test_crop_of_a_square_over_the_border_is_the_crop_of_the_padded_image(size, channels):
    # The crop pads only the square's own part: it must equal cropping an image already padded.
    rng = np.random.default_rng(size + channels)
    shape = (60, 80, channels) if channels else (60, 80)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    m = 150
    pad = ((m, m), (m, m)) + (((0, 0),) if channels else ())
    padded = np.pad(img, pad, constant_values=17)
    boxes = ((-30.3, -10, 20, 35.5), (70.2, 50, 110, 95), (-120, 5, -90, 40), (0, 0, 80, 60))
    for box in boxes:
        got, p = crop_square(img, box, size, 1.3, pad_value=17)
        want, q = crop_square(padded, tuple(v + m for v in box), size, 1.3, pad_value=17)
        assert p.x0 + m == pytest.approx(q.x0) and p.side == pytest.approx(q.side)
        np.testing.assert_array_equal(got, want)
