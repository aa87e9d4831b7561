"""Square object crops as in the DVMNet code, and their maps back to the image.

A crop is the square of side ``scale * max(w, h)`` centred on the box
(``scale = 1.15`` in the paper's code), padded with a constant where it leaves
the image, and resized to ``size x size``. Crop pixels relate to image pixels
by ``u_img = x0 + u_crop * side / size`` (same for v), so intrinsics, boxes
and points map exactly in both directions.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from dvmcli.geometry import crop_camera_rotation

__all__ = ["CropParams", "crop_frame_rotation", "crop_square", "square_box"]

DEFAULT_SCALE = 1.15  # the paper code's box enlargement


@dataclass(frozen=True)
class CropParams:
    """Where a crop came from, in full-image pixels (origin: top-left pixel corner)."""

    x0: float  # left edge of the square in the image, pixels (may be negative)
    y0: float  # top edge of the square in the image, pixels (may be negative)
    side: float  # side of the square in image pixels
    size: int  # side of the resized crop in crop pixels

    @property
    def scale(self) -> float:
        """Crop pixels per image pixel."""
        return self.size / self.side

    def to_image(self, uv: np.ndarray) -> np.ndarray:
        """Crop pixels ``(..., 2)`` to image pixels ``(..., 2)``."""
        uv = np.asarray(uv, dtype=np.float64)
        return uv / self.scale + np.array([self.x0, self.y0])

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels ``(..., 2)`` to crop pixels ``(..., 2)``."""
        uv = np.asarray(uv, dtype=np.float64)
        return (uv - np.array([self.x0, self.y0])) * self.scale

    def crop_K(self, K: np.ndarray) -> np.ndarray:
        """Intrinsics ``(3, 3)`` of the crop viewed as an image from the same camera."""
        A = np.array(
            [[self.scale, 0, -self.x0 * self.scale], [0, self.scale, -self.y0 * self.scale], [0, 0, 1]]
        )
        return A @ np.asarray(K, dtype=np.float64)

    def box_to_image(self, xyxy: np.ndarray) -> np.ndarray:
        """A box ``(4,)`` in crop pixels to image pixels."""
        return self.to_image(np.asarray(xyxy, dtype=np.float64).reshape(2, 2)).reshape(4)


def square_box(xyxy, scale: float = DEFAULT_SCALE) -> tuple[float, float, float]:
    """The enlarged square around a box: ``(x0, y0, side)`` in image pixels."""
    x0, y0, x1, y1 = (float(v) for v in xyxy)
    if not (x1 - x0 > 0 and y1 - y0 > 0):
        raise ValueError(f"box {[x0, y0, x1, y1]} has no area")
    side = max(x1 - x0, y1 - y0) * scale
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return cx - 0.5 * side, cy - 0.5 * side, side


def crop_square(
    image: np.ndarray,
    xyxy,
    size: int,
    scale: float = DEFAULT_SCALE,
    pad_value: int | tuple[int, ...] = 0,
    interpolation: int | None = None,
) -> tuple[np.ndarray, CropParams]:
    """Cut the enlarged square around ``xyxy`` out of ``image`` and resize it.

    Args:
        image: ``(H, W)`` or ``(H, W, C)`` array.
        xyxy: box ``(x0, y0, x1, y1)`` in image pixels.
        size: output side in pixels.
        scale: enlargement of the longer box side.
        pad_value: fill for the parts of the square outside the image.
        interpolation: OpenCV flag; area averaging when shrinking, linear otherwise.

    Returns:
        ``(size, size[, C])`` crop of the same dtype, and its :class:`CropParams`.
    """
    x0, y0, side = square_box(xyxy, scale)
    params = CropParams(x0=x0, y0=y0, side=side, size=int(size))
    s = params.scale
    # One affine warp does the shift, the scale and the padding together.
    A = _to_cv_affine(np.array([[s, 0, -x0 * s], [0, s, -y0 * s]]))
    if interpolation is None:
        interpolation = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    if interpolation == cv2.INTER_AREA:
        # warpAffine has no area mode: shrink the region first, then warp.
        return _crop_area(image, params, pad_value), params
    n = 1 if image.ndim == 2 else image.shape[2]
    border = pad_value if isinstance(pad_value, tuple) else (pad_value,) * max(n, 1)
    out = cv2.warpAffine(
        image, A, (params.size, params.size), flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT, borderValue=border,
    )  # fmt: skip
    return out, params


def _to_cv_affine(A: np.ndarray) -> np.ndarray:
    """A 2x3 affine in corner-origin pixel coordinates to OpenCV's convention,
    where integer coordinates are pixel centres: ``b' = b + 0.5 A 1 - 0.5``."""
    A = np.asarray(A, dtype=np.float64).copy()
    A[:, 2] += 0.5 * A[:, :2].sum(axis=1) - 0.5
    return A


def _crop_area(image: np.ndarray, p: CropParams, pad_value) -> np.ndarray:
    """Pad-and-cut the square at integer-rounded bounds, then area-resize it."""
    h, w = image.shape[:2]
    ix0, iy0 = int(np.floor(p.x0)), int(np.floor(p.y0))
    ix1, iy1 = int(np.ceil(p.x0 + p.side)), int(np.ceil(p.y0 + p.side))
    pads = (max(0, -iy0), max(0, iy1 - h), max(0, -ix0), max(0, ix1 - w))
    n = 1 if image.ndim == 2 else image.shape[2]
    border = pad_value if isinstance(pad_value, tuple) else (pad_value,) * n
    # Only the square's part inside the image is padded: padding the whole image first copied it
    # for every crop (most of the detector's ~40 crops a query).
    region = image[max(iy0, 0) : max(min(iy1, h), 0), max(ix0, 0) : max(min(ix1, w), 0)]
    if any(pads):
        if region.size == 0:  # the square misses the image: all padding
            region = np.empty((iy1 - iy0, ix1 - ix0) + image.shape[2:], image.dtype)
            region[...] = border[0] if n == 1 else np.asarray(border[:n], image.dtype)
        else:
            region = cv2.copyMakeBorder(region, *pads, cv2.BORDER_CONSTANT, value=border)
    # Area-shrink to the rounded region's own scale, then a sub-pixel warp fixes
    # the rounding so the map stays exactly CropParams'.
    rs = p.size / p.side
    tw, th = max(1, round(region.shape[1] * rs)), max(1, round(region.shape[0] * rs))
    small = cv2.resize(region, (tw, th), interpolation=cv2.INTER_AREA)
    sx, sy = tw / region.shape[1], th / region.shape[0]
    # crop = rs * (img - x0) and img = ix0 + u_small / sx (cv2.resize keeps corners).
    A = _to_cv_affine(np.array([[rs / sx, 0, (ix0 - p.x0) * rs], [0, rs / sy, (iy0 - p.y0) * rs]]))
    out = cv2.warpAffine(
        small, A, (p.size, p.size), flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=border,
    )  # fmt: skip
    return out


def crop_frame_rotation(K_crop: np.ndarray, size: int) -> np.ndarray:
    """``Rv`` ``(3,3)``: camera frame -> virtual frame of a ``size`` crop with intrinsics ``K_crop``."""
    c = torch.tensor([size / 2, size / 2], dtype=torch.float64)
    return crop_camera_rotation(torch.as_tensor(K_crop, dtype=torch.float64), c).numpy()
