"""The lite detector's first stage: every proposal of a query, with its ranking features.

Proposals come from the proposal head's peaks (class-agnostic), the target head's (the reference's
object), the connected regions of the prompt's colours, each box's foreground extent, and image
segments (:mod:`dvmcli.detect.segments`, where ``LiteConfig.segment_proposals`` asks). The query is
resized to the working image first (:func:`working_shape`); boxes come back in the query's pixels.

Its functions take the :class:`~dvmcli.detect.lite.LiteDetector` whose parts they run as ``det``.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import torch

from dvmcli.detect.heads import decode
from dvmcli.detect.maps import (
    STRIDE,
    best_descriptor_map,
    colour_backprojection,
    colour_index,
    head_inputs,
    target_inputs,
    to_tensor,
)
from dvmcli.detect.prompt import ParsedPrompt, colour_likelihood, parse_prompt
from dvmcli.detect.ranking import RANK_FEATURES, rank_features
from dvmcli.detect.reference import Reference, reference_features
from dvmcli.detect.segments import segment_boxes
from dvmcli.eval.metrics import box_iou

__all__ = ["first_stage", "nms", "target_map", "trained_working_size", "working_shape"]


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


@torch.inference_mode()
def first_stage(det, image: np.ndarray, prompt: str | None = None,
                reference: np.ndarray | None = None,
                reference_box=None) -> tuple[np.ndarray, np.ndarray, ParsedPrompt]:  # fmt: skip
    """Every proposal of ``image``.

    Returns boxes ``(N, 4)`` xyxy in image px, their ranking inputs ``(N, len(RANK_FEATURES))``
    and the parsed prompt.
    """
    if det.config.threads:
        torch.set_num_threads(det.config.threads)
    h, w = image.shape[:2]
    W, H = working_shape(w, h, det.size_for(w, h))
    work = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA if W < w else cv2.INTER_LINEAR)
    inp = head_inputs(det.extractor, to_tensor(work))
    out = det.head(inp)[0]
    boxes, obj = decode(out, det.config.max_proposals, det.config.min_peak)
    ref = reference_features(det, reference, reference_box) if reference is not None else None
    # The query's cell embeddings, read by the target head and the appearance feature alike.
    app = det.appearance(inp)[0] if det.appearance is not None and ref is not None else None
    index = colour_index(work) if ref is not None else None  # one colour conversion for every box
    tgt = target_map(det, work, inp, out, ref, app, index) if app is not None else None
    if tgt is not None and det.config.target_proposals:
        tb, _ = decode(tgt, det.config.target_proposals, det.config.min_peak)
        boxes = np.concatenate([boxes.reshape(-1, 4), tb])
        obj = np.concatenate([obj, centre_objectness(out, tb)])
    parsed = parse_prompt(prompt)
    like = _colour_map(work, parsed)
    if like is not None:
        boxes, obj = colour_proposals(work, out, like, boxes, obj)
    if len(boxes):
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, W)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, H)
        ok = (boxes[:, 2] - boxes[:, 0] >= 2) & (boxes[:, 3] - boxes[:, 1] >= 2)
        boxes, obj = boxes[ok], obj[ok]
    cap = det.config.max_proposals + (det.config.target_proposals if tgt is not None else 0)
    keep = nms(boxes, obj, det.config.nms_iou)[:cap]
    boxes, obj = boxes[keep], obj[keep]
    if det.config.refine and len(boxes):
        boxes, obj = refined_extents(boxes, obj, out)
    det.whole_image_features = None
    if ref is None:
        feats = rank_features(work, inp, out, boxes, obj, like, ref)
    else:
        # The whole image is scored in the same pass, as one more row.
        whole = np.array([[0.0, 0.0, float(W), float(H)]])
        top = np.array([float(obj.max()) if len(obj) else 0.0])
        rows = rank_features(work, inp, out, np.concatenate([boxes.reshape(-1, 4), whole]),
                             np.concatenate([obj, top]), like, ref, tgt, app, index)  # fmt: skip
        feats, det.whole_image_features = rows[:-1], rows[-1]
        extra = segment_pool(det, work, inp, out, like, ref, tgt, app, index)
        if extra is not None:
            boxes = np.concatenate([boxes.reshape(-1, 4), extra[0]])
            feats = np.concatenate([feats, extra[1]])
    scale = np.array([w / W, h / H, w / W, h / H])
    return boxes * scale, feats, parsed


def centre_objectness(out: torch.Tensor, boxes: np.ndarray) -> np.ndarray:
    """``(N,)`` the proposal head's heat (of its output ``out`` ``(6, h, w)``) at the cell of each
    box's centre, ``boxes`` ``(N, 4)`` working px: the objectness of boxes another source
    proposed, so that the rankers weigh objectness the same whichever source proposed a box."""
    heat = torch.sigmoid(out[0])
    cc = ((boxes[:, 0] + boxes[:, 2]) / 2 // STRIDE).clip(0, heat.shape[1] - 1).astype(int)
    rr = ((boxes[:, 1] + boxes[:, 3]) / 2 // STRIDE).clip(0, heat.shape[0] - 1).astype(int)
    return heat[rr, cc].numpy().astype(np.float64)


def segment_pool(det, work, inp, out, like, ref, tgt, app, index):
    """The best ``LiteConfig.segment_proposals`` segment boxes of the working image by the first
    stage's ranking, after non-maximum suppression: ``(K, 4)`` boxes in working px and their rank
    features ``(K, len(RANK_FEATURES))``; None where they are off."""
    k = det.config.segment_proposals
    if not k:
        return None
    sb = segment_boxes(work, det.config.segment_scale)
    feats = rank_features(work, inp, out, sb, centre_objectness(out, sb), like, ref, tgt, app, index)
    feats[:, RANK_FEATURES.index("segment")] = 1.0
    keep = nms(sb, det.rank(feats), det.config.nms_iou, limit=k)
    return sb[keep], feats[keep]


def target_map(det, work: np.ndarray, inp: torch.Tensor, out: torch.Tensor, ref: Reference,
               app: torch.Tensor, index: np.ndarray | None = None) -> torch.Tensor | None:  # fmt: skip
    """The target head's output ``(6, h, w)`` on a working image, or None without a target head
    (or the reference's pooled embedding). ``app``: the query's cell embeddings ``(D, h, w)``;
    ``index``: ``work``'s :func:`~dvmcli.detect.maps.colour_index` if the caller has it."""
    emb = ref.embedding
    if det.target is None or emb is None:
        return None
    best = best_descriptor_map(inp[0, :64], ref.cells)
    colour = torch.from_numpy(colour_backprojection(work, ref.hist, index))[None]
    x = target_inputs(inp, out[None], app[None], emb[None], best[None], colour[None])
    return det.target(x)[0]


def refined_extents(boxes: np.ndarray, obj: np.ndarray, out: torch.Tensor):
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


def colour_proposals(work, out, like, boxes, obj):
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
