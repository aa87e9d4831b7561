"""The lite detector's learned heads on frozen XFeat maps: proposals, appearance, target.

Each reads :func:`~dvmcli.detect.maps.head_inputs` (XFeat's 1/8 map plus colour statistics, one
cell per 8x8 pixels) and answers per cell; :func:`decode` turns a proposal or target head's output
into boxes (CenterNet's decoding). Frames: boxes ``(x0, y0, x1, y1)`` in working-image pixels.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from dvmcli.detect.maps import IN_CHANNELS, STRIDE, TARGET_IN_CHANNELS

__all__ = ["AppearanceHead", "ProposalHead", "TargetHead", "decode", "detector_parts", "pool_embedding"]


class ProposalHead(nn.Module):
    """Class-agnostic object proposals per cell, CenterNet-style.

    Input ``(B, IN_CHANNELS, h, w)`` (:func:`head_inputs`). Output ``(B, 6, h, w)``:
    channel 0 centre-heatmap logits, 1-2 the centre's sub-cell offset (logits of
    a fraction of a cell, x then y), 3-4 log box width and height in cells,
    5 foreground logits. Dilated convolutions give a receptive field of 31
    cells (248 working px) without losing resolution.
    """

    def __init__(self, width: int = 64, dilations: tuple[int, ...] = (1, 2, 4, 8, 1),
                 in_channels: int = IN_CHANNELS):  # fmt: skip
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for d in dilations:
            layers += [nn.Conv2d(c, width, 3, padding=d, dilation=d), nn.GroupNorm(8, width), nn.ReLU()]
            c = width
        self.body = nn.Sequential(*layers)
        self.out = nn.Conv2d(width, 6, 1)
        with torch.no_grad():
            self.out.bias.zero_()
            self.out.bias[0] = -2.19  # CenterNet's prior: p = 0.1 before training

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(x))


class TargetHead(ProposalHead):
    """Proposals of one object, the reference's: a Siamese ProposalHead (SiamFC's idea, CenterNet's outputs).

    Input ``(B, TARGET_IN_CHANNELS, h, w)`` (:func:`target_inputs`); output ``(B, 6, h, w)``
    as :class:`ProposalHead`'s, but the heatmap peaks at the centre of the reference's
    object only and the foreground is that object's. Its context (a 31-cell receptive
    field) lets it weigh a cell's resemblance to the reference against its neighbours'.
    """

    def __init__(self, width: int = 64, dilations: tuple[int, ...] = (1, 2, 4, 8, 1)):
        super().__init__(width, dilations, in_channels=TARGET_IN_CHANNELS)


class AppearanceHead(nn.Module):
    """A learned per-cell appearance embedding on the head's inputs, for re-identifying the reference.

    ``(B, IN_CHANNELS, h, w)`` -> ``(B, dim, h, w)``, cell by cell (1x1 convolutions:
    a Deep Sets encoder, so that :func:`pool_embedding`'s foreground-weighted mean
    over a region is orderless and pose matters less). The learned counterpart of
    averaging raw descriptors; trained contrastively, a reference's pooled
    embedding against every object of a scene.
    """

    def __init__(self, dim: int = 64, width: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(IN_CHANNELS, width, 1), nn.ReLU(), nn.Conv2d(width, width, 1), nn.ReLU(),
            nn.Conv2d(width, dim, 1),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    def cells(self, x: torch.Tensor) -> torch.Tensor:
        """The same embedding of loose cells: ``(N, IN_CHANNELS)`` -> ``(N, dim)``."""
        for layer in self.net:
            if isinstance(layer, nn.Conv2d):
                x = F.linear(x, layer.weight[:, :, 0, 0], layer.bias)
            else:
                x = layer(x)
        return x


def detector_parts(state: dict[str, torch.Tensor]):
    """A lite-detector weights file's parts, by key prefix: the proposal head's state dict
    (``head.``), the appearance and target heads built and loaded (``app.``, ``tgt.``; None where
    the file has none) and the rankers (``rank.``)."""
    from dvmcli.weights import state_part

    app_state, tgt_state = state_part(state, "app."), state_part(state, "tgt.")
    app = tgt = None
    if app_state:
        app = AppearanceHead(dim=int(app_state["net.4.weight"].shape[0]))
        app.load_state_dict(app_state)
    if tgt_state:
        tgt = TargetHead(width=int(tgt_state["out.weight"].shape[1]))
        tgt.load_state_dict(tgt_state)
    return state_part(state, "head."), app, tgt, state_part(state, "rank.")


def pool_embedding(emb: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``emb`` ``(..., D, h, w)``, ``weights`` ``(..., h, w)`` -> unit ``(..., D)`` weighted means."""
    w = weights.unsqueeze(-3)
    return F.normalize((emb * w).sum((-1, -2)) / w.sum((-1, -2)).clamp_min(1e-6), dim=-1)


def decode(out: torch.Tensor, k: int, min_peak: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes from one head output ``(6, h, w)``: ``(N, 4)`` xyxy in working px and ``(N,)`` peak scores."""
    heat = torch.sigmoid(out[0])
    peaks = heat * (F.max_pool2d(heat[None, None], 3, 1, 1)[0, 0] == heat)
    scores, idx = peaks.flatten().topk(min(k, peaks.numel()))
    keep = scores >= min_peak
    scores, idx = scores[keep], idx[keep]
    h, w = heat.shape
    ys, xs = (idx // w).float(), (idx % w).float()
    cx = xs + torch.sigmoid(out[1].flatten()[idx])
    cy = ys + torch.sigmoid(out[2].flatten()[idx])
    bw = out[3].flatten()[idx].clamp(-3, 5).exp()
    bh = out[4].flatten()[idx].clamp(-3, 5).exp()
    boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1) * STRIDE
    return boxes.numpy().astype(np.float64), scores.numpy().astype(np.float64)
