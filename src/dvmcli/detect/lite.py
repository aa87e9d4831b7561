"""The ``lite`` open-set detector: class-agnostic proposals on XFeat, re-ranked by the reference.

The paper's detector in two steps, on the features layer instead of
GroundingDINO and DINOv2:

1. Proposals. A small head trained here (:class:`ProposalHead`, on `dvm synth
   --scenes`) reads frozen XFeat maps of the query plus colour statistics and
   predicts, per 8x8-pixel cell, an object-centre heatmap, the box size and a
   foreground map (CenterNet's decoding, class-agnostic). Colour words of the
   prompt (:mod:`dvmcli.detect.prompt`) add the connected regions of that colour.
2. Ranking. Each proposal is scored by logistic regression (fitted on synth
   training scenes, stored with the head) on: its objectness, the prompt's
   colour inside it, the cosine similarity of its averaged XFeat descriptors to
   the reference's (the role DINOv2 plays in the paper), colour-histogram
   agreement, and dense matching evidence (how well the reference's cells find
   mutual nearest neighbours inside the box).

Frames: boxes are ``(x0, y0, x1, y1)`` pixels of the image given, origin at the
top-left corner of the top-left pixel. The working image is the query resized
so its longer side is :meth:`LiteDetector.size_for` (each side a multiple of 32):
the working size, or up to ``max_working_size`` for a larger query.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from dvmcli.detect.base import DETECTORS, Detection
from dvmcli.detect.keymatch import (
    box_features,
    calibrate,
    fuse_matches,
    match_counts,
    shape_descriptor,
    shape_similarities,
)
from dvmcli.detect.maps import (
    IN_CHANNELS,
    STRIDE,
    TARGET_IN_CHANNELS,
    best_descriptor_map,
    colour_backprojection,
    colour_histogram,
    colour_index,
    head_inputs,
    region_histogram,
    target_inputs,
    to_tensor,
)
from dvmcli.detect.prompt import ParsedPrompt, colour_likelihood, parse_prompt
from dvmcli.detect.refine import fuse, fusion_uses_similarity, logit, refine, refine_parts
from dvmcli.detect.segments import segment_boxes
from dvmcli.detect.verify import verify_parts, verify_similarity
from dvmcli.errors import WeightsError
from dvmcli.eval.metrics import box_iou
from dvmcli.features.base import Features

__all__ = [
    "DEFAULT_WEIGHTS",
    "RANK_FEATURES",
    "RANKINGS",
    "LiteConfig",
    "LiteDetector",
    "ProposalHead",
    "TargetHead",
    "decode",
    "detector_parts",
    "trained_working_size",
]

DEFAULT_WEIGHTS = "detector-lite"
DEFAULT_WORKING_SIZE = 320  # px, for weights that do not say what they were trained at
REF_SIZES = (64, 128, 192)  # reference crop sides, px: the object spans about 56, 111, 167 working px
# The ranking's inputs, in order; each ranking uses a subset (the paper's ablation).
# "segment": 1 for a box of dvmcli.detect.segments, 0 for the heads' (rankers can weigh the source).
RANK_FEATURES = ("objectness", "colour", "similarity", "histogram", "chamfer", "mutual", "appearance", "fill",
                 "coverage", "target", "target_iou", "segment")  # fmt: skip
RANKINGS = {
    "prompt": ("objectness", "colour", "fill", "coverage"),  # what the prompt and the proposal head say
    # the reference alone
    "reference": (
        "similarity",
        "histogram",
        "chamfer",
        "mutual",
        "appearance",
        "target",
        "target_iou",
        "segment",
    ),  # fmt: skip
    "both": RANK_FEATURES,
}


@dataclass(frozen=True)
class LiteConfig:
    """How the lite detector runs."""

    weights: str = DEFAULT_WEIGHTS  # head + ranking weights: a path or a bundled name
    # The query's longer side for proposals, px (sides rounded to multiples of 32). None: the size
    # the weights were trained at (`dvm train-detector --working-size`, in their metadata), else 320.
    working_size: int | None = None
    # A query larger than the working size runs at its own longer side up to this (None: always at
    # the working size). Shrinking the temple composites' 640x480 queries to 448 lost their small
    # objects (hit 0.250 at 448, 0.367 at 576, 0.350 at 640), while the 256 px studio scenes, already
    # enlarged to 448, lost hits when enlarged further (0.833 -> 0.817 at 576).
    max_working_size: int | None = 576
    max_proposals: int = 24  # heatmap peaks kept before ranking
    min_peak: float = 0.02  # heatmap peaks below this are no proposal
    nms_iou: float = 0.6  # proposals overlapping a better one more than this are dropped
    refine: bool = True  # also propose each box's foreground extent (see LiteDetector._refined)
    # The second stage (dvmcli.detect.refine): the first stage's best proposals re-examined on a
    # zoomed crop, their boxes corrected, their scores fused (and, for more than one, re-ranked).
    # 0: off. It needs a reference, a refinement head in the weights, and a ranking that reads the
    # reference ("both" or "reference"). 20: with the keypoint check after it (match_check), re-ranking
    # the best 20 found the most targets on the temple composites (hit 0.567 / 0.533 / 0.517 on three
    # sets at 7, 0.533 / 0.550 / 0.550 at 10, 0.567 / 0.550 / 0.567 at 14, 0.600 / 0.583 / 0.567 at 20,
    # 0.600 / 0.583 / 0.550 at 30) and on the tabletop scenes (0.520 -> 0.530 of 200), one in a hundred
    # fewer studio scenes (0.820 -> 0.810), for about a quarter more of the detector's time. Without
    # the check, 7 was best on held-out training-split scenes (3 to 20 compared there).
    second_stage: int = 20
    # Logits per unit of a proposal's outline cosine to the reference's beyond the proposals'
    # median (dvmcli.detect.keymatch.shape_similarities), added to the first stage's score only to
    # choose the ones the second stage refines (0: the first stage's order). It lets a proposal of
    # the reference's outline into the second stage where the first stage ranked it just out: at 0 /
    # 5 / 10 the three temple composite sets' hit rate 0.650 / 0.683 / 0.683, 0.683 / 0.700 / 0.700,
    # 0.650 / 0.667 / 0.667 (recall@10 0.800 / 0.817 / 0.833 on the first), the first 200 tabletop
    # scenes 0.510 at all three, the first 200 studio scenes 0.810 / 0.815 / 0.820.
    outline_prescreen: float = 10.0
    second_stage_passes: int = 1  # refine each box this many times (each pass re-crops around the last box)
    # The second stage in two steps: the best this many first, and the rest of second_stage only
    # where none of them reaches second_stage_sure (its fused probability); 0 or >= second_stage: all
    # in one batch. Where a refined box is already sure, the ones after it rarely win, and most of
    # a query's time goes to the crops: 58 of the first 100 studio scenes stopped after the first 7
    # and took 355 instead of 399 ms a query on average (one thread); the temple composites, where
    # few boxes are sure (4-6 of 60 stopped), and the tabletop scenes kept their hit rate (at 3
    # first, two composite sets lost one each; at 0.7 and 0.6 more stopped and the composites'
    # recall fell): docs/results.md, "Refining in two steps".
    second_stage_first: int = 7
    second_stage_sure: float = 0.8
    # The last look (dvmcli.detect.keymatch): the best this many candidates after the second stage are
    # re-ranked by their keypoint matches to the reference box (0: off; it needs a reference). After
    # the second stage's 20, checking 14 instead of 10 found 0.600 / 0.633 / 0.617 of the three temple
    # composite sets (0.600 / 0.583 / 0.567 at 10), as many of 200 tabletop scenes (0.530) and one
    # fewer of 200 studio scenes (0.810 -> 0.805). Before the second stage re-ranked 20, 14 had
    # found one or two more composites and lost one tabletop and one studio scene.
    match_check: int = 14
    # The target head's best peaks added as proposals (0: none; needs a reference), kept beside the
    # max_proposals of the proposal head: ranked by the proposal head's objectness, they used to be
    # crowded out where the scene holds many objects. On the temple composites the two heads' peaks
    # (24 and 6, 24 and 12) held a box at IoU >= 0.5 in 0.650 and 0.733 of the queries.
    target_proposals: int = 12
    # Boxes of image segments (dvmcli.detect.segments: Felzenszwalb's segments and their touching
    # pairs, at segment_scale) where a reference is given: class-agnostic boxes where the heads,
    # learned on renders, miss real objects. All are ranked by the first stage (their "segment"
    # rank feature 1), and the best this many, after non-maximum suppression at nms_iou, join the
    # heads' proposals. 0: off.
    segment_proposals: int = 0
    segment_scale: float = 100.0  # Felzenszwalb's scale: higher, fewer and larger segments
    # A reference used whole (no reference box) is an object-centred photo; then the whole query is
    # used too unless a proposal's appearance cosine beats the whole query's by this much (None: never).
    whole_image_margin: float | None = 0.1
    # ... and unless the ranking gives that proposal at least this probability: on object-centred
    # photos an unsure box is more often a part or the background than the object. With the
    # 448-px file, 0.5, 0.6, 0.7 and 0.8 let 4, 1, 0 and 0 of the 60 real fox queries be cut to a
    # part of the scene (each then lost its answer); 0.8 keeps a margin.
    whole_image_min_score: float = 0.8
    ranking: str = "both"  # "both", "prompt" (objectness + colour) or "reference" (its features only)
    min_score: float = 0.05  # below this ranking probability: no detection, the whole image is used
    # Below this bbox.score a warning says the object may be misdetected. The score is a probability
    # that the box is on the object (the rankers' and the fusions' logistic outputs, the last look's
    # calibrated: dvmcli.detect.keymatch.calibrate; all fitted on held-out scenes), so below 0.5 a
    # miss is likelier than a hit; the estimate's confidence is multiplied by it too
    # (Detection.calibrated).
    unsure_score: float = 0.5
    keep: int = 10  # proposals reported in the result (best first)
    threads: int | None = None  # torch threads; None leaves torch's setting

    def __post_init__(self) -> None:
        if self.ranking not in RANKINGS:
            raise ValueError(f"unknown ranking {self.ranking!r}; valid: {', '.join(sorted(RANKINGS))}")
        if self.working_size is not None and self.working_size < 64:
            raise ValueError(f"working_size must be at least 64, got {self.working_size}")
        if self.max_working_size is not None and self.max_working_size < 64:
            raise ValueError(f"max_working_size must be at least 64 or None, got {self.max_working_size}")
        if self.match_check < 0:
            raise ValueError(f"match_check must be >= 0, got {self.match_check}")
        if self.segment_proposals < 0 or not self.segment_scale > 0:
            raise ValueError(
                f"segment_proposals must be >= 0 and segment_scale > 0, got {self.segment_proposals}, "
                f"{self.segment_scale}"
            )
        if not (np.isfinite(self.outline_prescreen) and self.outline_prescreen >= 0):
            raise ValueError(f"outline_prescreen must be a finite number >= 0, got {self.outline_prescreen}")
        if self.second_stage_first < 0:
            raise ValueError(f"second_stage_first must be >= 0, got {self.second_stage_first}")
        if not 0.0 < self.second_stage_sure <= 1.0:
            raise ValueError(f"second_stage_sure must be in (0, 1], got {self.second_stage_sure}")
        if self.second_stage < 0 or self.second_stage_passes < 1:
            raise ValueError(
                f"second_stage must be >= 0 and second_stage_passes >= 1, got {self.second_stage}, "
                f"{self.second_stage_passes}"
            )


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


def _summed_area(x: np.ndarray) -> np.ndarray:
    """``(h, w)`` or ``(C, h, w)`` float32 -> ``(h + 1, w + 1)`` or ``(C, h + 1, w + 1)`` float64
    summed-area table (a zero row and column first); OpenCV's, channel by channel, is several
    times numpy's two cumsums."""
    x = np.ascontiguousarray(x, np.float32)
    if x.ndim == 2:
        return cv2.integral(x, sdepth=cv2.CV_64F)
    return np.stack([cv2.integral(c, sdepth=cv2.CV_64F) for c in x])


def _box_sums(sat: np.ndarray, x0, y0, x1, y1) -> np.ndarray:
    """Sums over ``[y0, y1) x [x0, x1)`` of the map behind :func:`_summed_area` ``sat``; integer
    bounds ``(N,)`` -> ``(..., N)``."""
    return sat[..., y1, x1] - sat[..., y0, x1] - sat[..., y1, x0] + sat[..., y0, x0]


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


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float, limit: int | None = None) -> list[int]:
    """Indices kept by greedy non-maximum suppression, best first; at most ``limit`` of them."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores), kind="stable")
    area = (b[:, 2] - b[:, 0]).clip(0) * (b[:, 3] - b[:, 1]).clip(0)
    keep: list[int] = []
    alive = np.ones(len(b), bool)
    for i in order:
        if limit is not None and len(keep) >= limit:
            break
        if not alive[i]:
            continue
        keep.append(int(i))
        iw = (np.minimum(b[i, 2], b[:, 2]) - np.maximum(b[i, 0], b[:, 0])).clip(0)
        ih = (np.minimum(b[i, 3], b[:, 3]) - np.maximum(b[i, 1], b[:, 1])).clip(0)
        inter = iw * ih
        alive &= inter / np.maximum(area[i] + area - inter, 1e-12) <= iou
    return keep


def _colour_map(work: np.ndarray, prompt: ParsedPrompt) -> np.ndarray | None:
    """``(H, W)`` likelihood of the prompt's colours (the best of them per pixel), None without colours."""
    if not prompt.has_colour:
        return None
    return np.max([colour_likelihood(work, rgb) for _, rgb in prompt.colours], axis=0)


def trained_working_size(path) -> int | None:
    """The working size a lite-detector file was trained at (its metadata's summary), if it says."""
    import json

    from dvmcli.weights import safetensors_metadata

    try:
        size = json.loads(safetensors_metadata(path).get("summary", "{}")).get("working_size")
    except (OSError, ValueError, json.JSONDecodeError):
        return None
    return int(size) if isinstance(size, int) and size >= 64 else None


def working_shape(w: int, h: int, size: int) -> tuple[int, int]:
    """(W, H) multiples of 32 with the longer side about ``size``."""
    s = size / max(w, h)
    return max(32, int(round(w * s / 32)) * 32), max(32, int(round(h * s / 32)) * 32)


@dataclass
class _RefScale:
    size: int  # crop side, px
    object_px: float  # the object's longer side in this crop, px
    cells: torch.Tensor  # (M, 64) descriptors of the reference's foreground cells
    mean: torch.Tensor  # (64,) foreground-weighted mean descriptor, unit norm
    hist: np.ndarray  # colour histogram of the foreground
    embedding: torch.Tensor | None  # (D,) pooled AppearanceHead embedding, if the weights have one


@dataclass
class _Reference:
    scales: list[_RefScale] = field(default_factory=list)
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


@DETECTORS.register("lite", help="class-agnostic proposals on XFeat, ranked by prompt colour and reference")
class LiteDetector:
    """The default detector: see the module docstring. Called as ``det(image, prompt=, reference=)``."""

    name = "lite"

    def __init__(self, config: LiteConfig | None = None, head: ProposalHead | None = None,
                 ranker: dict[str, torch.Tensor] | None = None, pretrained: bool = True,
                 appearance: AppearanceHead | None = None, target: TargetHead | None = None,
                 refiner=None, fusion: dict[str, torch.Tensor] | None = None, verifier=None,
                 **overrides) -> None:  # fmt: skip
        """``overrides`` replace fields of ``config`` (``ranking="prompt"``, ``weights=PATH``)."""
        from dataclasses import replace

        from dvmcli.features import get_extractor
        from dvmcli.weights import load_state_dict, resolve_weights

        self.config = replace(config or LiteConfig(), **overrides)
        self.extractor = get_extractor("xfeat", pretrained=pretrained)
        self.head = head or ProposalHead()
        self.appearance: AppearanceHead | None = appearance
        self.target: TargetHead | None = target
        self.refiner = refiner  # the second stage's RefineHead, or None
        self.fusion: dict[str, torch.Tensor] = dict(fusion or {})
        self.verifier = verifier  # the second stage's VerifyNet, or None
        self.weights_name, self.sha256 = "random", ""
        if head is None and pretrained:
            rw = resolve_weights(self.config.weights)
            state = load_state_dict(rw.path)
            head_state, self.appearance, self.target, ranker = detector_parts(state)
            try:
                self.refiner, self.fusion = refine_parts(state)
            except (RuntimeError, KeyError) as exc:
                first = str(exc).splitlines()[0]
                raise WeightsError(f"{rw.path}: its refinement head does not load ({first})") from None
            try:
                self.verifier = verify_parts(state)
            except (RuntimeError, KeyError) as exc:
                first = str(exc).splitlines()[0]
                raise WeightsError(f"{rw.path}: its verifier does not load ({first})") from None
            if fusion_uses_similarity(self.fusion) and self.verifier is None:
                raise WeightsError(f"{rw.path}: its score fusion weighs a verifier the file does not have")
            try:
                self.head.load_state_dict(head_state, strict=True)
            except RuntimeError as exc:
                first = str(exc).splitlines()[0]
                raise WeightsError(f"{rw.path}: not lite-detector weights ({first})") from None
            self.weights_name, self.sha256 = rw.name, rw.sha256
            trained_at = trained_working_size(rw.path)
        else:
            trained_at = None
        # The scale the heads learned objects at: a detector run at another one sees other sizes.
        self.working_size = int(self.config.working_size or trained_at or DEFAULT_WORKING_SIZE)
        # Channels-last weights make the heads' convolutions run channels-last: 0.93x the
        # detector's time a query (two threads, the bundled examples at 640x480, interleaved),
        # the same boxes within 5e-5 px.
        for part in (self.head, self.appearance, self.target, self.refiner, self.verifier):
            if part is not None:
                part.eval().to(memory_format=torch.channels_last)
        # Ranking: per ranking name, weights over RANK_FEATURES (0 where unused) and a bias.
        # Rankers fitted before features were added weigh the new ones 0.
        self.ranker = {
            k: F.pad(v, (0, len(RANK_FEATURES) - v.shape[-1])) if k.endswith((".w", ".w1")) else v
            for k, v in (ranker or {}).items()
        }
        self._ref_cache: tuple[str, _Reference] | None = None
        self.last_proposals: list[dict] = []
        self.whole_image_features: np.ndarray | None = None  # rank features of the whole image, last call

    def clear_cache(self) -> None:
        """Forget the last reference's features (they are reused while the reference stays the same)."""
        self._ref_cache = None

    @property
    def similarity_index(self) -> int:
        """The rank feature reported as ``bbox.similarity``: the cosine of the averaged learned
        appearance embeddings where the weights have them, else of the averaged raw XFeat descriptors."""
        return RANK_FEATURES.index("appearance" if self.appearance is not None else "similarity")

    # ------------------------------------------------------------------ reference
    @torch.no_grad()
    def reference_features(self, image: np.ndarray, box=None) -> _Reference:
        """Averaged descriptors, foreground cells and colour histogram of the reference, at REF_SIZES."""
        from dvmcli.crop import crop_square

        h, w = image.shape[:2]
        xyxy = tuple(box) if box is not None else (0.0, 0.0, float(w), float(h))
        key = hashlib.sha1(image.tobytes() + np.asarray(xyxy, np.float64).tobytes()).hexdigest()
        if self._ref_cache is not None and self._ref_cache[0] == key:
            return self._ref_cache[1]
        scale = 1.15
        ref = _Reference(box=xyxy)
        crops = [crop_square(image, xyxy, s, scale)[0] for s in REF_SIZES]
        for s, crop in zip(REF_SIZES, crops, strict=True):
            x = to_tensor(crop)
            inp = head_inputs(self.extractor, x)
            fg = torch.sigmoid(self.head(inp)[0, 5])
            desc = inp[0, :64]
            wgt = fg.flatten()
            mean = F.normalize((desc.flatten(1) * wgt).sum(1), dim=0)
            sel = wgt >= min(0.5, float(wgt.max()))
            cells = desc.flatten(1)[:, sel].T.contiguous()
            fg_px = cv2.resize(fg.numpy(), (s, s), interpolation=cv2.INTER_LINEAR)
            emb = None if self.appearance is None else pool_embedding(self.appearance(inp)[0], fg)
            ref.scales.append(_RefScale(s, s / scale, cells, mean, colour_histogram(crop, fg_px), emb))
        self._ref_cache = (key, ref)
        return ref

    # ------------------------------------------------------------------ scoring
    def rank_features(self, work: np.ndarray, inp: torch.Tensor, out: torch.Tensor, boxes: np.ndarray,
                      objectness: np.ndarray, like: np.ndarray | None, ref: _Reference | None,
                      tgt: torch.Tensor | None = None,
                      app: torch.Tensor | None = None,
                      index: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """``(N, len(RANK_FEATURES))`` ranking inputs of boxes in working px.

        ``like``: the prompt's colour likelihood over ``work`` (:func:`_colour_map`), or None.
        ``tgt``: the target head's output ``(6, h, w)`` (:meth:`target_map`), or None.
        ``app``: the appearance head's cell embeddings ``(D, h, w)`` of ``inp`` (the appearance
        feature stays 0 without them). ``index``: ``work``'s :func:`~dvmcli.detect.maps.colour_index`
        if the caller has it.
        """
        Hc, Wc = inp.shape[-2:]
        H, W = work.shape[:2]
        fg = torch.sigmoid(out[5])
        fg_px = cv2.resize(fg.numpy(), (W, H), interpolation=cv2.INTER_LINEAR)
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        feats = np.zeros((len(b), len(RANK_FEATURES)))
        if not len(b):
            return feats
        # Every box's integer bounds at once; the sums over boxes come from summed-area tables, so
        # the cost is one pass over each map instead of one slice a box.
        x0 = np.clip(np.floor(b[:, 0]), 0, W - 1).astype(int)
        y0 = np.clip(np.floor(b[:, 1]), 0, H - 1).astype(int)
        x1 = np.clip(np.ceil(b[:, 2]), x0 + 1, W).astype(int)
        y1 = np.clip(np.ceil(b[:, 3]), y0 + 1, H).astype(int)
        area = ((x1 - x0) * (y1 - y0)).astype(np.float64)
        fg_sat = _summed_area(fg_px)
        obj = np.asarray(objectness, np.float64)
        feats[:, 0] = np.log(obj + 1e-4) - np.log1p(-np.minimum(obj, 0.9999))
        # Box quality: how much of the box is object, and how much of the object nearby it holds
        # (a box cutting through an object, or around two, scores low).
        inside = _box_sums(fg_sat, x0, y0, x1, y1)
        ex, ey = (x1 - x0) // 4 + 1, (y1 - y0) // 4 + 1
        around = _box_sums(fg_sat, np.maximum(x0 - ex, 0), np.maximum(y0 - ey, 0),
                           np.minimum(x1 + ex, W), np.minimum(y1 + ey, H))  # fmt: skip
        feats[:, 7] = inside / area
        feats[:, 8] = inside / np.maximum(around, 1e-6)
        # Pixel weights are the foreground map + 1e-3: a box on background still has a weight.
        if like is not None:
            wpx = fg_px + 1e-3
            feats[:, 1] = _box_sums(_summed_area(like * wpx), x0, y0, x1, y1) / (inside + 1e-3 * area)
        if tgt is not None:
            # The target heatmap's best peak over the box's middle half (its centre cell at least),
            # and the soft IoU of the box with the target's foreground.
            t_heat = torch.sigmoid(tgt[0]).numpy()
            t_fg = cv2.resize(torch.sigmoid(tgt[5]).numpy(), (W, H), interpolation=cv2.INTER_LINEAR)
            mx, my = (b[:, 2] - b[:, 0]) / 4, (b[:, 3] - b[:, 1]) / 4
            tc0 = np.clip((b[:, 0] + mx) // STRIDE, 0, Wc - 1).astype(int)
            tr0 = np.clip((b[:, 1] + my) // STRIDE, 0, Hc - 1).astype(int)
            tc1 = np.clip(np.ceil((b[:, 2] - mx) / STRIDE), tc0 + 1, Wc).astype(int)
            tr1 = np.clip(np.ceil((b[:, 3] - my) / STRIDE), tr0 + 1, Hc).astype(int)
            cells = zip(tr0, tr1, tc0, tc1, strict=True)
            peak = np.array([t_heat[r0:r1, c0:c1].max() for r0, r1, c0, c1 in cells], np.float64)
            feats[:, 9] = np.log(peak + 1e-4) - np.log1p(-np.minimum(peak, 0.9999))
            t_in = _box_sums(_summed_area(t_fg), x0, y0, x1, y1)
            feats[:, 10] = t_in / np.maximum(float(t_fg.sum(dtype=np.float64)) + area - t_in, 1e-6)
        if ref is None:
            return feats
        c0, r0 = np.minimum(x0 // STRIDE, Wc - 1), np.minimum(y0 // STRIDE, Hc - 1)
        c1 = np.minimum(np.maximum(c0 + 1, -(-x1 // STRIDE)), Wc)
        r1 = np.minimum(np.maximum(r0 + 1, -(-y1 // STRIDE)), Hc)
        fg_c = fg.numpy()
        # The box's foreground-weighted mean descriptor (cell weights: foreground + 1e-3).
        mean = _box_sums(_summed_area(inp[0, :64].numpy() * (fg_c + 1e-3)), c0, r0, c1, r1)  # (64, N)
        mean /= np.maximum(np.linalg.norm(mean, axis=0), 1e-12)
        side = np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
        gap = np.abs(np.log(np.maximum(side, 1.0)[:, None] / np.array([rs.object_px for rs in ref.scales])))
        pick = gap.argmin(1)  # the reference scale nearest each box's size
        if app is not None:
            # Cell weights: the confident foreground, + 1e-4 so a box on background has an embedding.
            pooled = _box_sums(_summed_area(app.numpy() * (fg_c * (fg_c > 0.5) + 1e-4)), c0, r0, c1, r1)
            pooled /= np.maximum(np.linalg.norm(pooled, axis=0), 1e-12)
        if index is None:
            index = colour_index(work)
        flat = inp[0, :64].flatten(1)
        for k, rs in enumerate(ref.scales):
            sel = np.nonzero(pick == k)[0]
            if not len(sel):
                continue
            # Products and sums, not numpy's matmul: its BLAS threads would then spin against torch's.
            feats[sel, 2] = (rs.mean.double().numpy()[:, None] * mean[:, sel]).sum(0)
            if app is not None and rs.embedding is not None:
                feats[sel, 6] = (rs.embedding.double().numpy()[:, None] * pooled[:, sel]).sum(0)
            for n in sel:
                wpx = fg_px[y0[n] : y1[n], x0[n] : x1[n]] + 1e-3
                hist = region_histogram(index[y0[n] : y1[n], x0[n] : x1[n]], wpx)
                feats[n, 3] = float(np.sqrt(hist * rs.hist).sum())
            if not len(rs.cells):
                continue
            # Each reference cell's cosine to every query cell, once; a box reads its window.
            sim = (rs.cells @ flat).numpy().reshape(-1, Hc, Wc)  # (M, Hc, Wc)
            best_ref = sim.argmax(0)  # each query cell's nearest reference cell, whatever the box
            rows = np.arange(len(rs.cells))
            for n in sel:
                win = sim[:, r0[n] : r1[n], c0[n] : c1[n]].reshape(len(rows), -1)
                top, arg = win.max(1), win.argmax(1)
                w = c1[n] - c0[n]
                back = best_ref[r0[n] + arg // w, c0[n] + arg % w]
                feats[n, 4] = float(top.mean())
                feats[n, 5] = float(((back == rows) & (top > 0.7)).mean())
        return feats

    def rank(self, feats: np.ndarray, ranking: str | None = None) -> np.ndarray:
        """Probability that each proposal is the object, ``(N,)``, under a ranking (LiteConfig.ranking).

        A ranking is a logistic regression (``NAME.w``, ``NAME.b``) or a one-hidden-layer
        network scored listwise (``NAME.w1``, ``.b1``, ``.w2``, ``.b2``) whose score is
        calibrated into a probability by ``sigmoid(NAME.a * score + NAME.c)``.
        """
        ranking = ranking or self.config.ranking
        r = {k[len(ranking) + 1 :]: v.double().numpy() for k, v in self.ranker.items()
             if k.startswith(ranking + ".")}  # fmt: skip
        if "w1" in r:
            hidden = np.maximum(feats @ r["w1"].T + r["b1"], 0.0)
            z = float(r["a"]) * (hidden @ r["w2"] + float(r["b2"])) + float(r["c"])
        elif "w" in r:
            z = feats @ r["w"] + float(r["b"])
        else:  # untrained: objectness and colour only, by hand
            z = feats[:, 0] + 4.0 * feats[:, 1]
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    # ------------------------------------------------------------------ the call
    def size_for(self, w: int, h: int) -> int:
        """The working image's longer side for a ``w`` x ``h`` query, px: the working size, or the
        query's own longer side where that is larger, up to ``LiteConfig.max_working_size``."""
        cap = self.config.max_working_size
        if cap is None or max(w, h) <= self.working_size:
            return self.working_size
        return max(self.working_size, min(max(w, h), cap))

    @torch.inference_mode()
    def proposals(self, image: np.ndarray, prompt: str | None = None, reference: np.ndarray | None = None,
                  reference_box=None) -> tuple[np.ndarray, np.ndarray, ParsedPrompt]:  # fmt: skip
        """Every proposal of ``image``.

        Returns boxes ``(N, 4)`` xyxy in image px, their ranking inputs ``(N, len(RANK_FEATURES))``
        and the parsed prompt.
        """
        if self.config.threads:
            torch.set_num_threads(self.config.threads)
        h, w = image.shape[:2]
        W, H = working_shape(w, h, self.size_for(w, h))
        work = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA if W < w else cv2.INTER_LINEAR)
        inp = head_inputs(self.extractor, to_tensor(work))
        out = self.head(inp)[0]
        boxes, obj = decode(out, self.config.max_proposals, self.config.min_peak)
        ref = self.reference_features(reference, reference_box) if reference is not None else None
        # The query's cell embeddings, read by the target head and the appearance feature alike.
        app = self.appearance(inp)[0] if self.appearance is not None and ref is not None else None
        index = colour_index(work) if ref is not None else None  # one colour conversion for every box
        tgt = self.target_map(work, inp, out, ref, app, index) if app is not None else None
        if tgt is not None and self.config.target_proposals:
            tb, _ = decode(tgt, self.config.target_proposals, self.config.min_peak)
            # Their objectness is the proposal head's heat at their centre cell: the rankers weigh
            # objectness the same whichever head proposed the box.
            heat = torch.sigmoid(out[0])
            cc = ((tb[:, 0] + tb[:, 2]) / 2 // STRIDE).clip(0, heat.shape[1] - 1).astype(int)
            rr = ((tb[:, 1] + tb[:, 3]) / 2 // STRIDE).clip(0, heat.shape[0] - 1).astype(int)
            boxes = np.concatenate([boxes.reshape(-1, 4), tb])
            obj = np.concatenate([obj, heat[rr, cc].numpy().astype(np.float64)])
        parsed = parse_prompt(prompt)
        like = _colour_map(work, parsed)
        if like is not None:
            boxes, obj = self._colour_proposals(work, out, like, boxes, obj)
        if len(boxes):
            boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, W)
            boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, H)
            ok = (boxes[:, 2] - boxes[:, 0] >= 2) & (boxes[:, 3] - boxes[:, 1] >= 2)
            boxes, obj = boxes[ok], obj[ok]
        cap = self.config.max_proposals + (self.config.target_proposals if tgt is not None else 0)
        keep = nms(boxes, obj, self.config.nms_iou)[:cap]
        boxes, obj = boxes[keep], obj[keep]
        if self.config.refine and len(boxes):
            boxes, obj = self._refined(boxes, obj, out)
        self.whole_image_features = None
        if ref is None:
            feats = self.rank_features(work, inp, out, boxes, obj, like, ref)
        else:
            # The whole image is scored in the same pass, as one more row.
            whole = np.array([[0.0, 0.0, float(W), float(H)]])
            top = np.array([float(obj.max()) if len(obj) else 0.0])
            rows = self.rank_features(work, inp, out, np.concatenate([boxes.reshape(-1, 4), whole]),
                                      np.concatenate([obj, top]), like, ref, tgt, app, index)  # fmt: skip
            feats, self.whole_image_features = rows[:-1], rows[-1]
            extra = self._segments(work, inp, out, like, ref, tgt, app, index)
            if extra is not None:
                boxes = np.concatenate([boxes.reshape(-1, 4), extra[0]])
                feats = np.concatenate([feats, extra[1]])
        scale = np.array([w / W, h / H, w / W, h / H])
        return boxes * scale, feats, parsed

    def _segments(self, work, inp, out, like, ref, tgt, app, index, limit: int | None = None):
        """The best ``limit`` (default ``LiteConfig.segment_proposals``) segment boxes of the working
        image by the first stage's ranking, after non-maximum suppression: ``(K, 4)`` boxes in
        working px and their rank features ``(K, len(RANK_FEATURES))``; None where they are off."""
        k = self.config.segment_proposals if limit is None else limit
        if not k:
            return None
        sb = segment_boxes(work, self.config.segment_scale)
        # Their objectness is the proposal head's heat at their centre, as for the target head's boxes.
        heat = torch.sigmoid(out[0])
        cc = ((sb[:, 0] + sb[:, 2]) / 2 // STRIDE).clip(0, heat.shape[1] - 1).astype(int)
        rr = ((sb[:, 1] + sb[:, 3]) / 2 // STRIDE).clip(0, heat.shape[0] - 1).astype(int)
        feats = self.rank_features(work, inp, out, sb, heat[rr, cc].numpy().astype(np.float64), like, ref,
                                   tgt, app, index)  # fmt: skip
        feats[:, RANK_FEATURES.index("segment")] = 1.0
        keep = nms(sb, self.rank(feats), self.config.nms_iou, limit=k)
        return sb[keep], feats[keep]

    def target_map(self, work: np.ndarray, inp: torch.Tensor, out: torch.Tensor, ref: _Reference,
                   app: torch.Tensor, index: np.ndarray | None = None) -> torch.Tensor | None:  # fmt: skip
        """The target head's output ``(6, h, w)`` on a working image, or None without a target head
        (or the reference's pooled embedding). ``app``: the query's cell embeddings ``(D, h, w)``;
        ``index``: ``work``'s :func:`~dvmcli.detect.maps.colour_index` if the caller has it."""
        emb = ref.embedding
        if self.target is None or emb is None:
            return None
        best = best_descriptor_map(inp[0, :64], ref.cells)
        colour = torch.from_numpy(colour_backprojection(work, ref.hist, index))[None]
        x = target_inputs(inp, out[None], app[None], emb[None], best[None], colour[None])
        return self.target(x)[0]

    def _refined(self, boxes: np.ndarray, obj: np.ndarray, out: torch.Tensor):
        """Each box plus, where it differs, the extent of the foreground map around its centre.

        The size regression is the head's weakest output (held-out L1 of log size
        0.45); the foreground map often bounds the object better, so both compete
        in the ranking (on 200 test-split scene pairs, boxes at IoU >= 0.5: 0.76
        from the regression, 0.805 with both).
        """
        fg = torch.sigmoid(out[5]).numpy()
        H, W = fg.shape[0] * STRIDE, fg.shape[1] * STRIDE
        fg = cv2.resize(fg, (W, H), interpolation=cv2.INTER_LINEAR) > 0.5
        extra_b, extra_s = [], []
        for b, s in zip(boxes, obj, strict=True):
            cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
            hw, hh = 0.65 * (b[2] - b[0]), 0.65 * (b[3] - b[1])
            x0, y0 = int(max(cx - hw, 0)), int(max(cy - hh, 0))
            x1, y1 = int(min(cx + hw, W)), int(min(cy + hh, H))
            ys, xs = np.nonzero(fg[y0:y1, x0:x1])
            if len(xs) < 16:
                continue
            r = np.array([x0 + xs.min(), y0 + ys.min(), x0 + xs.max() + 1, y0 + ys.max() + 1], float)
            if box_iou(r, b) < 0.9:
                extra_b.append(r)
                extra_s.append(s)
        if not extra_b:
            return boxes, obj
        return np.concatenate([boxes, np.asarray(extra_b)]), np.concatenate([obj, np.asarray(extra_s)])

    def refine_best(self, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
                    order: np.ndarray, k: int | None = None):  # fmt: skip
        """The refinement head on the best ``k`` proposals (default ``LiteConfig.second_stage``).

        ``boxes`` ``(N, 4)`` image px, ``order`` their ranking, best first. Returns the indices
        refined ``(k,)``, their refined boxes ``(k, 4)``, on-target probabilities ``(k,)`` and
        the verifier's cosines ``(k,)`` (None without a verifier); None
        where ``k`` is 0 or the weights lack the refinement, appearance or target head.
        """

        k = self.config.second_stage if k is None else k
        if not k or not self.has_second_stage or not len(order):
            return None
        top = order[:k]
        ref = self.reference_features(reference, reference_box)
        refined, p_on = refine(self, self.refiner, image, boxes[top], ref, self.config.second_stage_passes)
        sim = None
        if self.verifier is not None:
            sim = verify_similarity(self.verifier, reference, reference_box, image, refined)
        return top, refined, p_on, sim

    @property
    def has_second_stage(self) -> bool:
        """Whether the weights hold what the second stage runs: refinement, appearance and target heads."""
        return self.refiner is not None and self.target is not None and self.appearance is not None

    def reference_outline(self, reference: np.ndarray, reference_box) -> np.ndarray:
        """The reference box's :func:`~dvmcli.detect.keymatch.shape_descriptor`, computed once per
        reference (the pre-screen and the last look both read it)."""
        ref = self.reference_features(reference, reference_box)
        if ref.shape is None:
            ref.shape = shape_descriptor(reference, ref.box)
        return ref.shape

    def prescreen(self, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
                  p: np.ndarray, order: np.ndarray) -> np.ndarray:  # fmt: skip
        """The order ``(N,)`` in which the second stage takes the proposals: by the first stage's
        logit plus ``LiteConfig.outline_prescreen`` times each box's outline cosine beyond the
        median. ``boxes`` ``(N, 4)`` image px, ``p`` ``(N,)`` the first stage's probabilities;
        ``order`` comes back unchanged where the pre-screen or the second stage is off."""
        w, k = self.config.outline_prescreen, self.config.second_stage
        if not (w and k and self.has_second_stage) or len(order) <= k:
            return order  # nothing to choose: no second stage, or it takes every proposal
        cos = shape_similarities(self.reference_outline(reference, reference_box), image, boxes)
        z = logit(p) + w * (cos - float(np.median(cos)))
        return np.argsort(-z, kind="stable")

    def second_stage(self, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
                     p: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, ...]:  # fmt: skip
        """The refinement head on the best ``LiteConfig.second_stage`` proposals (image px), the
        first ``LiteConfig.second_stage_first`` of them before the rest, which are skipped where
        one of the first reaches ``LiteConfig.second_stage_sure``.

        Returns the boxes with those refined, their probabilities (fused, :func:`dvmcli.detect.refine.fuse`,
        for the refined ones) and the new order: the refined ones first, by fused probability, then
        the rest as before. Unchanged where the stage is off or the weights have no refinement head.
        """

        k, first = self.config.second_stage, self.config.second_stage_first
        two_steps = 0 < first < min(k, len(order))
        best = self.refine_best(image, reference, reference_box, boxes, order, first if two_steps else k)
        if best is None:
            return boxes, p, order
        top, refined, p_on, sim = best
        fused = fuse(self.fusion, p[top], p_on, sim)
        if two_steps and fused.max() < self.config.second_stage_sure:
            # Each box is refined and fused on its own, so the rest join the first ones unchanged.
            more = self.refine_best(image, reference, reference_box, boxes, order[first:], k - first)
            top, refined = np.concatenate([top, more[0]]), np.concatenate([refined, more[1]])
            fused = np.concatenate([fused, fuse(self.fusion, p[more[0]], more[2], more[3])])
        n = len(top)
        boxes, p = boxes.copy(), p.copy()
        boxes[top] = refined
        p[top] = fused
        return boxes, p, np.concatenate([top[np.argsort(-p[top], kind="stable")], order[n:]])

    def match_stage(self, image: np.ndarray, reference: np.ndarray, reference_box, boxes: np.ndarray,
                    p: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The best ``LiteConfig.match_check`` candidates re-scored by their keypoint matches to the
        reference (:mod:`dvmcli.detect.keymatch`). Returns the probabilities ``(N,)`` with those
        fused, all of them calibrated (:func:`~dvmcli.detect.keymatch.calibrate`), and the new
        order: the re-scored ones first, then the rest as before."""
        k = min(self.config.match_check, len(order))
        if not k:
            return p, order
        ref = self.reference_features(reference, reference_box)
        if ref.keypoints is None:
            ref.keypoints = box_features(self.extractor, reference, np.asarray([ref.box]))[0]
        top = order[:k]
        p = p.copy()
        counts = match_counts(self.extractor, ref.keypoints, image, boxes[top])
        outline = self.reference_outline(reference, reference_box)
        p[top] = fuse_matches(p[top], counts, shape=shape_similarities(outline, image, boxes[top]))
        # Calibrated once for every candidate (monotone): the reported scores keep one scale.
        return calibrate(p), np.concatenate([top[np.argsort(-p[top], kind="stable")], order[k:]])

    def _colour_proposals(self, work, out, like, boxes, obj):
        n, _, stats, _ = cv2.connectedComponentsWithStats((like > 0.5).astype(np.uint8), connectivity=8)
        heat = torch.sigmoid(out[0]).numpy()
        extra_b, extra_s = [], []
        min_area = 0.002 * work.shape[0] * work.shape[1]
        for i in range(1, n):
            x, y, bw, bh, area = stats[i]
            if area < min_area:
                continue
            region = heat[y // STRIDE : -(-(y + bh) // STRIDE), x // STRIDE : -(-(x + bw) // STRIDE)]
            extra_b.append([x, y, x + bw, y + bh])
            extra_s.append(float(region.max()) if region.size else 0.0)
        if not extra_b:
            return boxes, obj
        return np.concatenate([boxes, np.asarray(extra_b, float)]), np.concatenate([obj, np.asarray(extra_s)])

    def __call__(self, image: np.ndarray, prompt: str | None = None, reference: np.ndarray | None = None,
                 box=None, reference_box=None) -> Detection:  # fmt: skip
        h, w = image.shape[:2]
        boxes, feats, parsed = self.proposals(image, prompt, reference, reference_box)
        ranking = self.config.ranking if reference is not None else "prompt"
        warnings = []
        if parsed.ungrounded:
            warnings.append(
                "the lite detector cannot ground the prompt word(s) "
                + ", ".join(repr(x) for x in parsed.ungrounded)
                + " (it reads colour names only)"
                + ("; the reference's features rank the proposals" if reference is not None else "")
            )
        if reference is None and not parsed.has_colour:
            warnings.append("no reference and no colour in the prompt: proposals ranked by objectness alone")
        if not len(boxes):
            self.last_proposals = []
            warnings.append("the detector found no object: the whole image was used")
            return Detection((0.0, 0.0, float(w), float(h)), 0.0, None, "full-image", (), tuple(warnings))
        p = self.rank(feats, ranking)
        order = np.argsort(-p, kind="stable")

        def ranked() -> tuple[dict, ...]:
            return tuple(
                {"xyxy": [float(v) for v in boxes[i]], "score": float(p[i]),
                 "similarity": float(feats[i, self.similarity_index]) if reference is not None else None}
                for i in order[: self.config.keep]
            )  # fmt: skip

        best = order[0]
        whole, margin = self.whole_image_features, self.config.whole_image_margin
        if margin is not None and whole is not None and reference_box is None:
            # Decided on the first stage's scores, which the rule was tuned on: the fused scores run
            # higher, and with them the rule let six fox queries be cut to parts of the scene.
            k = self.similarity_index
            unsure = p[best] < self.config.whole_image_min_score
            if feats[best, k] < whole[k] + margin or unsure:
                why = (
                    f"the best proposal's score {p[best]:.2f} < {self.config.whole_image_min_score}"
                    if unsure
                    else f"no proposal resembles it clearly better than the whole query "
                    f"({feats[best, k]:.2f} vs {whole[k]:.2f} + {margin})"
                )
                warnings.append(f"the reference is used whole and {why}: the whole query was used")
                full = (0.0, 0.0, float(w), float(h))
                props = ranked()
                self.last_proposals = list(props)
                return Detection(full, float(p[best]), float(whole[k]), "full-image", props, tuple(warnings))
        if reference is not None and ranking != "prompt":
            order = self.prescreen(image, reference, reference_box, boxes, p, order)
            boxes, p, order = self.second_stage(image, reference, reference_box, boxes, p, order)
            p, order = self.match_stage(image, reference, reference_box, boxes, p, order)
            best = order[0]
        props = ranked()
        self.last_proposals = list(props)
        if p[best] < self.config.min_score:
            warnings.append(
                f"no confident detection (best score {p[best]:.2f} < {self.config.min_score}): "
                "the whole image was used"
            )
            return Detection((0.0, 0.0, float(w), float(h)), float(p[best]), None, "full-image",
                             props, tuple(warnings))  # fmt: skip
        sim = float(feats[best, self.similarity_index]) if reference is not None else None
        xyxy = tuple(float(v) for v in boxes[best])
        if p[best] < self.config.unsure_score:
            warnings.append(
                f"the object may be misdetected: the box's score {p[best]:.2f} < {self.config.unsure_score}"
            )
        return Detection(xyxy, float(p[best]), sim, "detector", props, tuple(warnings), calibrated=True)
