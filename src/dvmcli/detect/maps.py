"""What the lite detector's heads read, cell by cell: shared by its first and second stage.

The proposal head (:mod:`dvmcli.detect.lite`) and the second stage that refines
its boxes (:mod:`dvmcli.detect.refine`) read the same per-cell inputs: frozen
XFeat maps at 1/8 of the image with colour statistics, and the reference's
correlation with each cell. They live here so that both stages import them
from one place and neither imports the other's internals.

Shapes: images ``(B, 3, H, W)`` float RGB in [0, 1], H and W multiples of 32;
cell maps ``(B, C, H/8, W/8)``.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "HIST_BINS",
    "IN_CHANNELS",
    "STRIDE",
    "TARGET_IN_CHANNELS",
    "best_descriptor_map",
    "colour_backprojection",
    "colour_backprojections",
    "colour_histogram",
    "colour_index",
    "head_inputs",
    "region_histogram",
    "target_inputs",
    "to_tensor",
]

STRIDE = 8  # XFeat's descriptor map is 1/8 of the image
IN_CHANNELS = 64 + 1 + 6  # XFeat descriptors, XFeat reliability, colour mean and spread per cell
HIST_BINS = (8, 3, 3)  # hue, saturation, value bins of the colour histograms
# The target head's inputs: the proposal head's inputs and outputs, then the reference's
# correlation with each cell (appearance cosine, best raw-descriptor cosine, colour
# back-projection) and the elementwise product of the cell's and the reference's embeddings.
TARGET_IN_CHANNELS = IN_CHANNELS + 6 + 3 + 64


def target_inputs(inp: torch.Tensor, out: torch.Tensor, app: torch.Tensor, ref_emb: torch.Tensor,
                  best_desc: torch.Tensor, colour: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """The target head's input ``(B, TARGET_IN_CHANNELS, h, w)``.

    ``inp`` ``(B, IN_CHANNELS, h, w)`` head inputs, ``out`` ``(B, 6, h, w)`` the proposal head's
    output, ``app`` ``(B, D, h, w)`` the appearance head's cell embeddings (any norm),
    ``ref_emb`` ``(B, D)`` the reference's unit pooled embedding, ``best_desc`` and ``colour``
    ``(B, 1, h, w)`` from :func:`best_descriptor_map` and :func:`colour_backprojection`.
    """
    app = F.normalize(app, dim=1)
    prod = app * ref_emb[:, :, None, None]
    # sqrt(D) brings the product of two unit vectors' entries to about unit scale.
    return torch.cat([inp, out, prod.sum(1, keepdim=True), best_desc, colour, prod * app.shape[1] ** 0.5], 1)


def best_descriptor_map(desc: torch.Tensor, ref_cells: torch.Tensor) -> torch.Tensor:
    """``desc`` ``(..., 64, h, w)`` unit XFeat descriptors, ``ref_cells`` ``(M, 64)`` -> ``(..., 1, h, w)``:
    each cell's best cosine to a reference foreground cell (0 with no reference cells)."""
    h, w = desc.shape[-2:]
    if not len(ref_cells):
        return desc.new_zeros(desc.shape[:-3] + (1, h, w))
    best = (ref_cells.to(desc.dtype) @ desc.flatten(-2)).max(-2).values
    return best.view(desc.shape[:-3] + (1, h, w))


def colour_backprojection(
    image: np.ndarray, ref_hist: np.ndarray, index: np.ndarray | None = None
) -> np.ndarray:
    """``(H/8, W/8)`` float32 in [0, 1]: how much more common each cell's colours are on the
    reference's object than in this image (Swain and Ballard's ratio histogram).

    ``image`` ``(H, W, 3)`` uint8 RGB, H and W multiples of 8; ``ref_hist`` from :func:`colour_histogram`;
    ``index``: the image's :func:`colour_index` where the caller has it already.
    """
    idx = (colour_index(image) if index is None else index).reshape(-1)
    here = np.bincount(idx, minlength=len(ref_hist)) / idx.size
    ratio = ref_hist / (ref_hist + here + 1e-6)
    per_px = ratio[idx].reshape(image.shape[:2]).astype(np.float32)
    cells = (image.shape[1] // STRIDE, image.shape[0] // STRIDE)
    return cv2.resize(per_px, cells, interpolation=cv2.INTER_AREA)


def colour_backprojections(images: np.ndarray, ref_hist: np.ndarray) -> np.ndarray:
    """:func:`colour_backprojection` of each of ``(B, H, W, 3)`` uint8 RGB images of one size, in
    one colour conversion: ``(B, H/8, W/8)`` float32."""
    B, H, W = images.shape[:3]
    n = len(ref_hist)
    idx = colour_index(images.reshape(B * H, W, 3)).reshape(B, H * W)
    here = np.bincount((idx + n * np.arange(B)[:, None]).reshape(-1), minlength=B * n).reshape(B, n)
    ratio = ref_hist / (ref_hist + here / (H * W) + 1e-6)
    per_px = np.take_along_axis(ratio, idx, 1).astype(np.float32)
    # 8 x 8 means: what INTER_AREA computes for an exact eighth.
    return per_px.reshape(B, H // STRIDE, STRIDE, W // STRIDE, STRIDE).mean((2, 4), dtype=np.float32)


def head_inputs(extractor, images: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` float RGB in [0, 1] (H, W multiples of 32) -> ``(B, IN_CHANNELS, H/8, W/8)``.

    XFeat is grey-level: the per-cell colour mean and spread carry what it cannot see.
    """
    desc, reliability = extractor.maps(images)
    mean = F.avg_pool2d(images, STRIDE)
    std = (F.avg_pool2d(images * images, STRIDE) - mean * mean).clamp_min(0).sqrt()
    return torch.cat([desc, reliability, mean - 0.5, 2 * std], dim=1)


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 RGB -> ``(1, 3, H, W)`` float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float().div_(255.0)


def colour_histogram(image: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted HSV histogram of ``(H, W, 3)`` uint8 RGB, normalised to sum 1, ``(prod(HIST_BINS),)``."""
    return region_histogram(colour_index(image), weights)


def region_histogram(index: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """:func:`colour_histogram` of the pixels whose :func:`colour_index` is ``index`` ``(h, w)``
    (a slice of a whole image's, so the colour conversion runs once for all its boxes)."""
    hist = np.bincount(index.reshape(-1), weights=weights.reshape(-1).astype(np.float64),
                       minlength=int(np.prod(HIST_BINS)))  # fmt: skip
    return hist / max(hist.sum(), 1e-9)


def _bin_table() -> np.ndarray:
    """``(1, 256, 3)`` uint8: each HSV channel value's share of its pixel's :data:`HIST_BINS` bin
    (hue in OpenCV's 0-179); the three shares sum to the bin (at most 71: no uint8 overflow)."""
    hb, sb, vb = HIST_BINS
    v = np.arange(256)
    shares = np.stack([(v * hb // 180) * sb * vb, (v * sb // 256) * vb, v * vb // 256], -1)
    return shares.astype(np.uint8)[None]


_BIN_TABLE = _bin_table()


def colour_index(image: np.ndarray) -> np.ndarray:
    """Each pixel's bin of :data:`HIST_BINS`, ``(H, W)`` int64, of ``(H, W, 3)`` uint8 RGB."""
    # A table lookup and a channel sum in OpenCV: 0.6x the time of the same integer arithmetic in numpy.
    shares = cv2.LUT(cv2.cvtColor(image, cv2.COLOR_RGB2HSV), _BIN_TABLE)
    return cv2.transform(shares, np.ones((1, 3), np.float32)).astype(np.int64)
