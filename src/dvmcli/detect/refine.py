"""The lite detector's second stage: a box-refinement head on a zoomed crop of each candidate.

The first stage sees the query at 320 px, where a typical object spans 5-10
cells of XFeat's 1/8 map, so its boxes are coarse: on test-split scenes half
of its misses were the right object under a box of IoU 0.2-0.5. The second
stage looks again, closer (Faster R-CNN's second stage, on a crop instead of
RoI pooling): a square crop twice the candidate's longer side, around its
centre, resized to :data:`REFINE_SIZE` px, goes through the same frozen parts
as the first stage (XFeat, the proposal, appearance and target heads, the
reference's correlations), and :class:`RefineHead` reads them with the
candidate's box drawn in as one more channel. It answers with the target's
box and the probability that the candidate lies on the target at all, fused
with the first stage's score (and re-ranking its best few, where
``LiteConfig.second_stage`` asks for more than the best one).

Frames: boxes ``(x0, y0, x1, y1)`` in pixels of the image given. Box offsets
are in units of the crop's side, so they do not depend on the object's size.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from dvmcli.crop import crop_square, square_box
from dvmcli.detect.maps import (
    STRIDE,
    TARGET_IN_CHANNELS,
    best_descriptor_map,
    colour_backprojections,
    head_inputs,
    target_inputs,
    to_tensor,
)

__all__ = ["REFINE_CONTEXT", "REFINE_IN_CHANNELS", "REFINE_SIZE", "VERIFY_SCALE", "RefineHead",
           "apply_deltas", "box_deltas", "crop_windows", "fuse", "fuse_inputs", "fusion_uses_similarity",
           "logit", "refine", "refine_inputs", "refine_loss", "refine_parts"]  # fmt: skip

REFINE_SIZE = 128  # crop side, px: 16x16 XFeat cells
REFINE_CONTEXT = 2.0  # crop side / the candidate's longer side: room for a box half the object's size
# The target head's inputs, its six outputs on the crop, and the candidate's box coverage per cell.
REFINE_IN_CHANNELS = TARGET_IN_CHANNELS + 6 + 1
# The verifier's cosine enters the fusion over InfoNCE's temperature (it was trained at 0.1).
VERIFY_SCALE = 10.0


class RefineHead(nn.Module):
    """The target's box and whether the candidate is on it, from a zoomed crop.

    Input ``(N, REFINE_IN_CHANNELS, 16, 16)`` (:func:`refine_inputs`). Output ``(N, 5)``:
    0-3 the target's ``x0, y0, x1, y1`` minus the candidate's, in crop sides
    (:func:`apply_deltas`); 4 the logit that the candidate lies on the target (IoU >= 0.25).
    Three dilated convolutions see the whole crop; two strided ones and a linear layer
    keep where things are, which a box needs and global pooling would lose.
    """

    def __init__(self, width: int = 96, in_channels: int = REFINE_IN_CHANNELS, hidden: int = 256):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for d in (1, 2, 4):
            layers += [nn.Conv2d(c, width, 3, padding=d, dilation=d), nn.GroupNorm(8, width), nn.ReLU()]
            c = width
        for _ in range(2):  # 16 -> 8 -> 4 cells
            layers += [nn.Conv2d(width, width, 3, stride=2, padding=1), nn.GroupNorm(8, width), nn.ReLU()]
        self.body = nn.Sequential(*layers)
        cells = (REFINE_SIZE // STRIDE // 4) ** 2
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(width * cells, hidden), nn.ReLU(), nn.Linear(hidden, 5)
        )
        with torch.no_grad():
            self.fc[-1].weight.mul_(0.1)  # start near "keep the candidate's box"
            self.fc[-1].bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.body(x))


def crop_windows(boxes: np.ndarray, context: float = REFINE_CONTEXT) -> np.ndarray:
    """``(N, 4)`` candidate boxes -> ``(N, 3)`` their crops' ``x0, y0, side`` in image px
    (:func:`dvmcli.crop.square_box` with ``context`` as its scale)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4).copy()
    # A degenerate box still gets a crop: at least one px each way.
    b[:, 2], b[:, 3] = np.maximum(b[:, 2], b[:, 0] + 1), np.maximum(b[:, 3], b[:, 1] + 1)
    return np.array([square_box(x, context) for x in b]).reshape(-1, 3)


def box_deltas(boxes: np.ndarray, targets: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """``(N, 4)`` offsets from candidate to target boxes in crop sides (the head's outputs 0-3)."""
    return (np.asarray(targets, np.float64) - np.asarray(boxes, np.float64)) / windows[:, 2:3]


def apply_deltas(boxes: np.ndarray, deltas: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """The inverse of :func:`box_deltas`; boxes kept at least one px wide and tall."""
    out = np.asarray(boxes, np.float64) + np.asarray(deltas, np.float64) * windows[:, 2:3]
    out[:, 2] = np.maximum(out[:, 2], out[:, 0] + 1.0)
    out[:, 3] = np.maximum(out[:, 3], out[:, 1] + 1.0)
    return out


def _coverage(lo: float, hi: float, n: int) -> np.ndarray:
    """How much of each of ``n`` unit cells the interval ``[lo, hi]`` covers, ``(n,)``."""
    edges = np.arange(n, dtype=np.float64)
    return (np.minimum(hi, edges + 1) - np.maximum(lo, edges)).clip(0.0, 1.0)


@torch.no_grad()
def refine_inputs(det, image: np.ndarray, boxes: np.ndarray, ref) -> tuple[torch.Tensor, np.ndarray]:
    """The head's inputs for candidate ``boxes`` ``(N, 4)`` of ``image`` ``(H, W, 3)`` uint8 RGB.

    ``det``: a :class:`~dvmcli.detect.lite.LiteDetector` with appearance and target heads;
    ``ref``: its reference features (:meth:`~dvmcli.detect.lite.LiteDetector.reference_features`).
    Returns ``(N, REFINE_IN_CHANNELS, 16, 16)`` float32 and the crop windows ``(N, 3)``.
    """
    windows = crop_windows(boxes)
    crops = [crop_square(image, (w[0], w[1], w[0] + w[2], w[1] + w[2]), REFINE_SIZE, 1.0)[0] for w in windows]
    x = torch.cat([to_tensor(c) for c in crops])
    inp = head_inputs(det.extractor, x)
    out = det.head(inp)
    app = det.appearance(inp)
    emb = ref.embedding[None].expand(len(crops), -1)
    cells = ref.cells
    best = best_descriptor_map(inp[:, :64], cells)
    colour = torch.from_numpy(colour_backprojections(np.stack(crops), ref.hist))[:, None]
    t_in = target_inputs(inp, out, app, emb, best, colour)
    tgt = det.target(t_in)
    g = REFINE_SIZE // STRIDE
    masks = np.zeros((len(crops), 1, g, g), np.float32)
    for i, (b, w) in enumerate(zip(np.asarray(boxes, np.float64).reshape(-1, 4), windows, strict=True)):
        c = (b - np.array([w[0], w[1], w[0], w[1]])) * g / w[2]
        masks[i, 0] = np.outer(_coverage(c[1], c[3], g), _coverage(c[0], c[2], g))
    return torch.cat([t_in, tgt, torch.from_numpy(masks)], 1).float(), windows


def refine(det, head: RefineHead, image: np.ndarray, boxes: np.ndarray, ref,
           passes: int = 1) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Refined boxes ``(N, 4)`` and the probability that each candidate is on the target ``(N,)``.

    ``passes`` > 1 refines the refined boxes again (the probability is the first pass's).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not len(boxes):
        return boxes, np.zeros(0)
    p_on = None
    with torch.no_grad():
        for _ in range(max(1, passes)):
            x, windows = refine_inputs(det, image, boxes, ref)
            y = head(x).double().numpy()
            boxes = apply_deltas(boxes, y[:, :4], windows)
            if p_on is None:
                p_on = 1.0 / (1.0 + np.exp(-np.clip(y[:, 4], -50, 50)))
    h, w = image.shape[:2]
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
    return boxes, p_on


def refine_loss(y: torch.Tensor, deltas: torch.Tensor, on: torch.Tensor,
                reg: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:  # fmt: skip
    """Smooth L1 on the box offsets of candidates on the target, BCE on the on-target logit.

    ``y`` ``(N, 5)`` head outputs, ``deltas`` ``(N, 4)`` :func:`box_deltas`, ``on`` ``(N,)`` 0/1;
    ``reg`` ``(N,)`` bool: the candidates whose offsets are learned (default: those on the target).
    """
    pos = on > 0.5 if reg is None else reg.bool()
    box = F.smooth_l1_loss(y[pos, :4], deltas[pos], beta=0.02, reduction="sum") / pos.sum().clamp_min(1)
    cls = F.binary_cross_entropy_with_logits(y[:, 4], on)
    return box * 10.0 + cls, {"box": float(box.detach()), "cls": float(cls.detach())}


def refine_parts(state: dict[str, torch.Tensor]) -> tuple[RefineHead | None, dict[str, torch.Tensor]]:
    """A lite-detector weights file's second stage: the refinement head (``refine.``, built and
    loaded; None where the file has none) and the fusion of the two stages' scores (``fuse.``)."""
    from dvmcli.weights import state_part

    sub = state_part(state, "refine.")
    head = None
    if sub:
        head = RefineHead(width=int(sub["body.0.weight"].shape[0]), hidden=int(sub["fc.1.weight"].shape[0]))
        head.load_state_dict(sub)
        head.eval()
    return head, state_part(state, "fuse.")


def logit(p: np.ndarray) -> np.ndarray:
    """``log(p / (1 - p))`` ``(N,)`` float64 of probabilities ``(N,)``, clipped to ``[1e-6, 1 - 1e-6]``
    first (the detector's stages fuse and calibrate scores as logits)."""
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    return np.log(p) - np.log1p(-p)


def fuse_inputs(p_rank: np.ndarray, p_on: np.ndarray, similarity: np.ndarray | None = None) -> np.ndarray:
    """``(N, 2)``: the logits of the first stage's ranking probability and the second's on-target
    one; ``(N, 3)`` with the verifier's cosine over its temperature (:data:`VERIFY_SCALE`) where
    ``similarity`` ``(N,)`` is given (:func:`dvmcli.detect.verify.verify_similarity`)."""
    cols = [logit(p_rank), logit(p_on)]
    if similarity is not None:
        cols.append(np.asarray(similarity, np.float64) * VERIFY_SCALE)
    return np.stack(cols, 1)


def fusion_uses_similarity(fusion: dict[str, torch.Tensor]) -> bool:
    """Whether a fusion was fitted with the verifier's cosine (three weights, not two)."""
    return "w" in fusion and int(fusion["w"].numel()) == 3


def fuse(fusion: dict[str, torch.Tensor], p_rank: np.ndarray, p_on: np.ndarray,
         similarity: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Probability ``(N,)`` that each refined candidate holds the target at IoU >= 0.5: a logistic
    regression (``fusion["w"]`` ``(2,)`` or ``(3,)``, ``fusion["b"]``) on :func:`fuse_inputs`;
    without one, the product of the two probabilities.

    Raises:
        ValueError: the fusion weighs the verifier's cosine and ``similarity`` is None.
    """
    if "w" not in fusion:
        return np.asarray(p_rank, np.float64) * np.asarray(p_on, np.float64)
    if fusion_uses_similarity(fusion):
        if similarity is None:
            raise ValueError("this score fusion weighs the verifier's cosine: give similarity")
    else:
        similarity = None
    z = fuse_inputs(p_rank, p_on, similarity) @ fusion["w"].double().numpy() + float(fusion["b"])
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
