"""Strict local maxima of a score map, the keypoint detectors' non-maximum suppression.

kornia's ``nms2d(x, (k, k), mask_only=True)`` compares each pixel with each of its
``k * k - 1`` neighbours in turn: 48 full-map passes for k = 5, 3.4-5.6 ms on a 512 px
map (XFeat, one and two threads). The same mask comes from the window's maximum
without its centre, built separably (a row pass, then a column pass): 9 passes.
"""

from __future__ import annotations

import torch

__all__ = ["strict_maxima"]


def strict_maxima(x: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """``(..., H, W)`` -> bool ``(..., H, W)``: where ``x`` is greater than every other value of its
    ``kernel_size`` square window (odd). Positions within ``kernel_size // 2`` of a border are
    never maxima, and a plateau has none, as kornia's ``nms2d(..., mask_only=True)``."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be odd and positive, got {kernel_size}")
    r = kernel_size // 2
    H, W = x.shape[-2:]
    mask = torch.zeros(x.shape, dtype=torch.bool, device=x.device)
    if r == 0:
        return mask.fill_(True)
    if H <= 2 * r or W <= 2 * r:
        return mask
    w = W - 2 * r  # interior columns; column j of a pass below is image column j + r
    # the row's window without its centre column, and with it
    side = None
    for d in range(-r, r + 1):
        if d:
            col = x[..., :, r + d : r + d + w]
            side = col if side is None else torch.maximum(side, col)
    row = torch.maximum(side, x[..., :, r : r + w])
    h = H - 2 * r
    # the other rows' full windows, and this row's window without its centre
    around = side[..., r : r + h, :]
    for d in range(-r, r + 1):
        if d:
            around = torch.maximum(around, row[..., r + d : r + d + h, :])
    mask[..., r : r + h, r : r + w] = x[..., r : r + h, r : r + w] > around
    return mask
