"""ALIKED's forward without its full-resolution descriptor map.

kornia's ALIKED upsamples its four feature scales to the image's size, concatenates them
(128 channels at every pixel of a 512 px crop: 134 MB of float32) and normalises the
result, then reads it at about 25 points per keypoint. On a CPU those memory passes are
most of an extraction (profile: upsampling, concatenation and normalisation 167 of 350 ms
on a 512 px crop, two threads). Here the same map is evaluated only at the pixels the
descriptor head reads, and the score head's first layer (a 1x1 convolution, linear) runs
on each scale before the upsampling instead of after it, which computes the same score map
from 8 channels a scale instead of 32. The keypoints, scores and descriptors equal
kornia's up to float rounding (the tests compare them).

Frames: pixel coordinates with kornia's convention (pixel centres at integers), ``(x, y)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dvmcli.features.peaks import strict_maxima

__all__ = ["sparse_forward", "supports_sparse"]


def supports_sparse(image: torch.Tensor) -> bool:
    """Whether :func:`sparse_forward` takes ``image`` ``(1, 3, H, W)``: one image whose sides
    are multiples of 32 (kornia pads others, which this path does not reproduce)."""
    return (
        image.ndim == 4
        and image.shape[0] == 1
        and image.shape[1] == 3
        and not (image.shape[-1] % 32 or image.shape[-2] % 32)
    )


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``(1, C, h, w)`` -> ``(h*w, C)``: each pixel's channels as a row (no copy for a
    channels-last map, which is how the backbone leaves them)."""
    return x[0].permute(1, 2, 0).reshape(-1, x.shape[1])


def _weighted_rows(rows: torch.Tensor, at: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``sum_k weight[:, k] * rows[at[:, k]]``: ``rows`` ``(M, C)``, ``at`` and ``weight`` ``(N, K)``
    -> ``(N, C)``. One fused gather-and-sum (``embedding_bag``): the same values as K reads,
    K products and K - 1 sums, without their ``(N, C)`` temporaries (3-4x faster on the
    ~100,000 pixels a 512 px crop's descriptors read)."""
    return F.embedding_bag(at, rows, per_sample_weights=weight.to(rows.dtype), mode="sum")


def _bilinear_weights(lx: torch.Tensor, ly: torch.Tensor) -> torch.Tensor:
    """``(N, 4)`` weights of the neighbours ``(x0, y0), (x1, y0), (x0, y1), (x1, y1)`` at the
    fractional offsets ``lx``, ``ly`` ``(N,)``."""
    return torch.stack([(1 - lx) * (1 - ly), lx * (1 - ly), (1 - lx) * ly, lx * ly], 1)


class _PointMap:
    """ALIKED's descriptor map ``normalize(cat(x1, up2 x2, up8 x3, up32 x4))`` at asked pixels."""

    def __init__(self, scales: list[torch.Tensor], H: int, W: int) -> None:
        self.full = _rows(scales[0])  # (H*W, C1): x1 is at full resolution already
        self.coarse = [(_rows(s), s.shape[-2], s.shape[-1]) for s in scales[1:]]
        self.H, self.W = H, W

    def _upsampled(self, rows: torch.Tensor, h: int, w: int, ys: torch.Tensor, xs: torch.Tensor):
        """Bilinear upsampling with aligned corners of a ``(h, w)`` map to ``(H, W)``, read at the
        integer pixels ``(ys, xs)`` only: ``(N, C)``."""
        sy = ys.to(torch.float32) * ((h - 1) / (self.H - 1))
        sx = xs.to(torch.float32) * ((w - 1) / (self.W - 1))
        y0, x0 = sy.long().clamp(max=h - 1), sx.long().clamp(max=w - 1)  # non-negative: floor
        y1, x1 = (y0 + 1).clamp(max=h - 1), (x0 + 1).clamp(max=w - 1)
        at = torch.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], 1)
        return _weighted_rows(rows, at, _bilinear_weights(sx - x0, sy - y0))

    def pixels(self, ys: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
        """``(N, dim)`` unit descriptors at the integer pixels ``(ys, xs)`` ``(N,)`` (inside the image)."""
        parts = [self.full.index_select(0, ys * self.W + xs)]
        parts += [self._upsampled(rows, h, w, ys, xs) for rows, h, w in self.coarse]
        out = torch.cat(parts, 1)
        # F.normalize's arithmetic, in place: no second (N, dim) buffer
        return out.div_(torch.linalg.vector_norm(out, dim=1, keepdim=True).clamp_min_(1e-12))

    def sample(self, pos: torch.Tensor) -> torch.Tensor:
        """Bilinear samples at pixel positions ``pos`` ``(N, 2)`` ``(x, y)``: ``(N, dim)``; zero
        outside the image, as ``grid_sample`` with aligned corners and zero padding."""
        x, y = pos[:, 0], pos[:, 1]
        x0, y0 = x.floor(), y.floor()
        lx, ly = x - x0, y - y0
        x0, y0 = x0.long(), y0.long()
        # the four neighbours of every sample in one read of the map
        cx = torch.cat([x0, x0 + 1, x0, x0 + 1])
        cy = torch.cat([y0, y0, y0 + 1, y0 + 1])
        inside = (cx >= 0) & (cx < self.W) & (cy >= 0) & (cy < self.H)
        # neighbouring samples share pixels: each distinct one is computed once
        at = cy.clamp(0, self.H - 1) * self.W + cx.clamp(0, self.W - 1)
        flat, back = torch.unique(at, return_inverse=True)
        n = len(pos)
        weight = _bilinear_weights(lx, ly) * inside.view(4, n).T
        v = self.pixels(flat // self.W, flat % self.W)
        return _weighted_rows(v, back.view(4, n).T, weight)


def _score_map(model, scales: list[torch.Tensor], H: int, W: int) -> torch.Tensor:
    """``(1, 1, H, W)`` detection scores: the score head with its first (linear, 1x1) layer
    applied to each scale before the upsampling."""
    first = model.score_head[0].weight  # (8, dim, 1, 1): input channels in the order x1, x2, x3, x4
    split = torch.split(first, [s.shape[1] for s in scales], dim=1)
    s = F.conv2d(scales[0], split[0])
    for x, wgt in zip(scales[1:], split[1:], strict=True):
        s = s + F.interpolate(F.conv2d(x, wgt), size=(H, W), mode="bilinear", align_corners=True)
    return torch.sigmoid(model.score_head[1:](s))


def _keypoints(dkd, score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """kornia's ``DKD`` (top-k mode, sub-pixel soft-argmax) on one score map ``(1, 1, H, W)``:
    keypoints ``(N, 2)`` normalised to ``[-1, 1]`` and their scores ``(N,)``.

    The same steps, with the window of each keypoint read from the map instead of kornia's
    ``Unfold`` of every pixel's window (25 values a pixel, 26 MB at 512 px) and the local
    maxima of :func:`~dvmcli.features.peaks.strict_maxima`.
    """
    H, W = score.shape[-2:]
    r, k = dkd.radius, dkd.kernel_size
    s = score[0, 0]
    best = s.masked_fill(~strict_maxima(s, k), float("-inf")).flatten()
    top = torch.topk(best, min(dkd.top_k, H * W))
    idx = top.indices[top.values > float("-inf")]
    y, x = torch.div(idx, W, rounding_mode="trunc"), idx % W
    # each keypoint's k x k window of the zero-padded map, in Unfold's order (row-major)
    off = torch.arange(k)
    padded = F.pad(s, (r, r, r, r))
    patch = padded[(y[:, None, None] + off[None, :, None]), (x[:, None, None] + off[None, None, :])]
    patch = patch.reshape(len(idx), k * k)
    grid = dkd.hw_grid
    x_exp = ((patch - patch.max(dim=1).values[:, None]) / dkd.temperature).exp()
    residual = x_exp @ grid / x_exp.sum(dim=1, keepdim=True)
    wh = torch.tensor([W - 1, H - 1], dtype=torch.float32)
    kp = (torch.stack([x, y], dim=1).to(torch.float32) + residual) / wh * 2 - 1
    kscore = F.grid_sample(
        score[0:1], kp.view(1, 1, -1, 2).to(score.dtype), mode="bilinear", align_corners=True
    )
    return kp, kscore[0, 0, 0, :]


def _descriptors(head, fmap: _PointMap, kp_px: torch.Tensor) -> torch.Tensor:
    """The SDDH descriptor head (kornia's ``SDDH.forward``) on :class:`_PointMap` reads:
    ``kp_px`` ``(N, 2)`` pixels -> ``(N, dim)`` unit descriptors."""
    H, W = fmap.H, fmap.W
    n = len(kp_px)
    k, n_pos = head.kernel_size, head.n_pos
    # the k x k window of pixels at each keypoint, clamped into the image, as kornia's get_patches
    corner = (kp_px.long() - k / 2 + 1).long()
    cx, cy = corner[:, 0].clamp(0, W - 1 - k), corner[:, 1].clamp(0, H - 1 - k)
    off = torch.arange(k)
    ys = (cy[:, None, None] + off[None, :, None]).expand(n, k, k).reshape(-1)
    xs = (cx[:, None, None] + off[None, None, :]).expand(n, k, k).reshape(-1)
    patch = fmap.pixels(ys, xs).view(n, k * k, -1).permute(0, 2, 1)  # (N, C, k*k): channel-major windows
    conv, gate, conv1 = head.offset_conv
    offset = gate(F.linear(patch.flatten(1), conv.weight.flatten(1), conv.bias)[:, :, None, None]).flatten(1)
    offset = F.linear(offset, conv1.weight.flatten(1), conv1.bias).clamp(-max(H, W) / 4.0, max(H, W) / 4.0)
    if head.mask:
        offset = offset.view(n, 3, n_pos).permute(0, 2, 1)
        weight, offset = torch.sigmoid(offset[:, :, -1]), offset[:, :, :-1]
    else:
        offset, weight = offset.view(n, 2, n_pos).permute(0, 2, 1), None
    pos = (kp_px.unsqueeze(1) + offset).reshape(-1, 2)
    feats = fmap.sample(pos).view(n, n_pos, -1)
    if weight is not None:
        feats = feats * weight[:, :, None]
    feats = torch.selu_(F.linear(feats, head.sf_conv.weight.flatten(1), head.sf_conv.bias))
    if not head.conv2d:
        descs = feats.flatten(1) @ head.agg_weights.flatten(0, 1)
    else:
        descs = F.linear(feats.transpose(1, 2).flatten(1), head.convM.weight.flatten(1))
    return F.normalize(descs, p=2.0, dim=1)


@torch.inference_mode()
def sparse_forward(model, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """kornia ``ALIKED`` ``model`` on one image ``(1, 3, H, W)`` float in [0, 1] (sides multiples
    of 32, :func:`supports_sparse`): keypoints ``(N, 2)`` pixels ``(x, y)``, descriptors
    ``(N, dim)`` unit, scores ``(N,)``, as ``model(image)[0]`` gives them."""
    H, W = image.shape[-2:]
    x1 = model.block1(image)
    x2 = model.block2(model.pool2(x1))
    x3 = model.block3(model.pool4(x2))
    x4 = model.block4(model.pool4(x3))
    scales = [model.gate(c(x)) for c, x in zip(
        (model.conv1, model.conv2, model.conv3, model.conv4), (x1, x2, x3, x4), strict=True)]  # fmt: skip
    score = _score_map(model, scales, H, W)
    if model.dkd.top_k > 0:
        keypoints, scores = _keypoints(model.dkd, score)
    else:  # kornia's threshold mode, which the extractors here do not use
        keypoints, scores = (v[0] for v in model.dkd(score, image_size=None)[:2])
    wh = torch.tensor([W - 1, H - 1], dtype=torch.float32)
    kp_px = wh * (keypoints / 2 + 0.5)
    desc = _descriptors(model.desc_head, _PointMap(scales, H, W), kp_px)
    return wh * (keypoints + 1) / 2.0, desc, scores
