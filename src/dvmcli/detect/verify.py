"""The lite detector's verification: which refined candidate shows the reference's object.

The first stage identifies the object through per-cell embeddings of frozen,
grey-level XFeat maps plus each cell's colour mean and spread; the second
stage's on-target logit reads the same. On test-split scenes 22 of the 35
wrong top boxes had the target among the first stage's best six, refined,
but neither score picked it. :class:`VerifyNet` looks at pixels instead: a
small convolutional network embeds a square RGB crop around a box (with the
box drawn in as a fourth channel) into a unit vector, trained here so that the
reference's crop lies closer to the target's crop than to any other object of
the scene (InfoNCE). Its cosine joins the second stage's score fusion
(:func:`dvmcli.detect.refine.fuse`), which re-ranks the refined candidates.

Frames: boxes ``(x0, y0, x1, y1)`` in pixels of the image given, origin at the
top-left corner of the top-left pixel.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["VERIFY_CONTEXT", "VERIFY_DIM", "VERIFY_SIZE", "VerifyNet", "standardise", "verify_crop",
           "verify_parts", "verify_similarity", "verify_tensor"]  # fmt: skip

VERIFY_SIZE = 64  # crop side, px (an object spans about 51 of them)
VERIFY_CONTEXT = 1.25  # crop side / the box's longer side: a rim of background, as the reference has
VERIFY_DIM = 128  # embedding size
# (output channels, stride) of each 3x3 convolution: 64 -> 32 -> 16 -> 8 -> 4 px maps.
VERIFY_LAYERS = ((32, 2), (48, 1), (64, 2), (64, 1), (128, 2), (128, 1), (192, 2))
# Colour channels are standardised with these (the box channel stays 0/1).
_MEAN, _STD = 0.45, 0.25


class VerifyNet(nn.Module):
    """A crop's identity embedding.

    Input ``(N, 4, VERIFY_SIZE, VERIFY_SIZE)`` (:func:`verify_tensor`): standardised RGB and the
    box (1 inside). Output ``(N, dim)`` unit vectors. The last map is pooled with the box's
    coverage (plus a floor, so that context still counts a little): the embedding describes
    what is in the box, not the whole crop.
    """

    def __init__(self, layers: tuple[tuple[int, int], ...] = VERIFY_LAYERS, dim: int = VERIFY_DIM):
        super().__init__()
        body: list[nn.Module] = []
        c = 4
        for out, stride in layers:
            body += [nn.Conv2d(c, out, 3, stride, 1, bias=False), nn.GroupNorm(8, out), nn.ReLU(inplace=True)]
            c = out
        self.body = nn.Sequential(*body)
        self.fc = nn.Linear(c, dim)

    def forward(self, x: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``dtype``: what the convolutions compute in (bfloat16 halves training time where the
        CPU has it natively; see :func:`dvmcli.features.compute_dtype`)."""
        from dvmcli.features import autocast

        with autocast(dtype):
            f = self.body(x.contiguous(memory_format=torch.channels_last)).float()
        m = F.adaptive_avg_pool2d(x[:, 3:4], f.shape[-2:]) + 0.1
        return F.normalize(self.fc((f * m).sum((2, 3)) / m.sum((2, 3))), dim=1)


def verify_crop(image: np.ndarray, box, size: int = VERIFY_SIZE) -> np.ndarray:
    """``(size, size, 4)`` uint8: the square crop around ``box`` (``VERIFY_CONTEXT`` times its
    longer side, zero outside the image) and the box's mask (255 inside) as a fourth channel.

    ``image`` ``(H, W, 3)`` uint8 RGB; ``box`` xyxy in its pixels (None: the whole image).
    """
    h, w = image.shape[:2]
    b = np.asarray((0, 0, w, h) if box is None else box, np.float64)
    cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    bw, bh = b[2] - b[0], b[3] - b[1]
    side = VERIFY_CONTEXT * max(bw, bh, 4.0)
    s = size / side
    M = np.array([[s, 0.0, size / 2 - cx * s], [0.0, s, size / 2 - cy * s]])
    flags = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    out = cv2.warpAffine(np.ascontiguousarray(image), M, (size, size), flags=flags,
                         borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
    mask = np.zeros((size, size), np.uint8)
    x0, y0 = size / 2 - bw / 2 * s, size / 2 - bh / 2 * s
    mask[max(int(round(y0)), 0) : int(round(size - y0)), max(int(round(x0)), 0) : int(round(size - x0))] = 255
    return np.concatenate([out, mask[..., None]], -1)


def verify_tensor(crops: np.ndarray | torch.Tensor) -> torch.Tensor:
    """``(N, S, S, 4)`` uint8 crops (:func:`verify_crop`) -> ``(N, 4, S, S)`` float32 network inputs."""
    x = torch.as_tensor(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float() / 255.0
    return standardise(x)


def standardise(x: torch.Tensor) -> torch.Tensor:
    """``(N, 4, S, S)`` crops in [0, 1] -> network inputs: the colour channels standardised in
    place (the box channel stays 0/1)."""
    x[:, :3] = (x[:, :3] - _MEAN) / _STD
    return x


@torch.no_grad()
def verify_similarity(net: VerifyNet, reference: np.ndarray, reference_box, image: np.ndarray,
                      boxes: np.ndarray) -> np.ndarray:  # fmt: skip
    """Cosine ``(N,)`` between the reference crop's embedding and each candidate box's.

    ``reference``, ``image``: ``(H, W, 3)`` uint8 RGB; ``reference_box``: xyxy or None (the whole
    reference); ``boxes`` ``(N, 4)`` xyxy in ``image`` px.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not len(boxes):
        return np.zeros(0)
    crops = np.stack([verify_crop(reference, reference_box)] + [verify_crop(image, b) for b in boxes])
    e = net(verify_tensor(crops))
    return (e[1:] @ e[0]).double().numpy()


def verify_parts(state: dict[str, torch.Tensor]) -> VerifyNet | None:
    """A lite-detector weights file's verifier (``verify.``, built and loaded), or None."""
    from dvmcli.weights import state_part

    sub = state_part(state, "verify.")
    if not sub:
        return None
    convs = sorted((k for k in sub if k.startswith("body.") and k.endswith(".weight") and sub[k].ndim == 4),
                   key=lambda k: int(k.split(".")[1]))  # fmt: skip
    # Each layer is conv, norm, ReLU; the strides are not in the state dict: they are VERIFY_LAYERS'.
    if len(convs) != len(VERIFY_LAYERS):
        raise KeyError(f"verify.: {len(convs)} convolutions, expected {len(VERIFY_LAYERS)}")
    layers = tuple((int(sub[k].shape[0]), s) for k, (_, s) in zip(convs, VERIFY_LAYERS, strict=True))
    net = VerifyNet(layers, dim=int(sub["fc.weight"].shape[0]))
    net.load_state_dict(sub)
    net.eval()
    return net
