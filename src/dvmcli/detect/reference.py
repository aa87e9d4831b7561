"""What the lite detector keeps of a reference: its box's descriptors, cells, colours and outline.

The reference box is cut at :data:`REF_SIZES` (the object spans about 56, 111 and 167 px there),
and each crop's foreground-weighted mean XFeat descriptor, foreground cells, colour histogram and
pooled appearance embedding are kept (:class:`RefScale`); a proposal is compared with the scale
nearest its own size. Computed once per reference and reused while it stays the same.

Its functions take the :class:`~dvmcli.detect.lite.LiteDetector` whose parts they run as ``det``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from dvmcli.detect.heads import pool_embedding
from dvmcli.detect.maps import colour_histogram, head_inputs, to_tensor
from dvmcli.features.base import Features

__all__ = ["REF_SIZES", "RefScale", "Reference", "reference_features"]

REF_SIZES = (64, 128, 192)  # reference crop sides, px: the object spans about 56, 111, 167 working px


@dataclass
class RefScale:
    """One crop size of the reference."""

    size: int  # crop side, px
    object_px: float  # the object's longer side in this crop, px
    cells: torch.Tensor  # (M, 64) descriptors of the reference's foreground cells
    mean: torch.Tensor  # (64,) foreground-weighted mean descriptor, unit norm
    hist: np.ndarray  # colour histogram of the foreground
    embedding: torch.Tensor | None  # (D,) pooled AppearanceHead embedding, if the weights have one


@dataclass
class Reference:
    """A reference box's features at every crop size."""

    scales: list[RefScale] = field(default_factory=list)
    box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # the reference box, image px
    keypoints: Features | None = None  # the box's features for dvmcli.detect.keymatch, made on first use
    shape: np.ndarray | None = None  # the box's dvmcli.detect.keymatch.shape_descriptor, made on first use

    @property
    def cells(self) -> torch.Tensor:
        """``(M, 64)`` foreground descriptors of every scale."""
        return torch.cat([s.cells for s in self.scales])

    @property
    def hist(self) -> np.ndarray:
        """The scales' mean colour histogram."""
        return np.mean([s.hist for s in self.scales], axis=0)

    @property
    def embedding(self) -> torch.Tensor | None:
        """``(D,)`` unit mean of the scales' pooled embeddings; None without an appearance head."""
        if any(s.embedding is None for s in self.scales):
            return None
        return F.normalize(torch.stack([s.embedding for s in self.scales]).mean(0), dim=0)


@torch.no_grad()
def reference_features(det, image: np.ndarray, box=None) -> Reference:
    """Averaged descriptors, foreground cells and colour histogram of the reference, at REF_SIZES."""
    from dvmcli.crop import crop_square

    h, w = image.shape[:2]
    xyxy = tuple(box) if box is not None else (0.0, 0.0, float(w), float(h))
    key = hashlib.sha1(image.tobytes() + np.asarray(xyxy, np.float64).tobytes()).hexdigest()
    if det._ref_cache is not None and det._ref_cache[0] == key:
        return det._ref_cache[1]
    scale = 1.15
    ref = Reference(box=xyxy)
    crops = [crop_square(image, xyxy, s, scale)[0] for s in REF_SIZES]
    for s, crop in zip(REF_SIZES, crops, strict=True):
        x = to_tensor(crop)
        inp = head_inputs(det.extractor, x)
        fg = torch.sigmoid(det.head(inp)[0, 5])
        desc = inp[0, :64]
        wgt = fg.flatten()
        mean = F.normalize((desc.flatten(1) * wgt).sum(1), dim=0)
        sel = wgt >= min(0.5, float(wgt.max()))
        cells = desc.flatten(1)[:, sel].T.contiguous()
        fg_px = cv2.resize(fg.numpy(), (s, s), interpolation=cv2.INTER_LINEAR)
        emb = None if det.appearance is None else pool_embedding(det.appearance(inp)[0], fg)
        ref.scales.append(RefScale(s, s / scale, cells, mean, colour_histogram(crop, fg_px), emb))
    det._ref_cache = (key, ref)
    return ref
