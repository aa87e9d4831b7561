"""The lite detector's second stage: box offsets, the zoomed inputs, the head's training, the fusion."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from dvmcli.detect.heads import AppearanceHead, ProposalHead, TargetHead
from dvmcli.detect.lite import LiteConfig, LiteDetector
from dvmcli.detect.refine import (
    REFINE_CONTEXT,
    REFINE_IN_CHANNELS,
    REFINE_SIZE,
    RefineHead,
    apply_deltas,
    box_deltas,
    crop_windows,
    fuse,
    fuse_inputs,
    refine_inputs,
    refine_loss,
    refine_parts,
)
from dvmcli.eval.metrics import box_iou
from dvmcli.train.detector import fit_fusion, train_refine_head

G = REFINE_SIZE // 8  # cells per crop side


def test_crop_windows_are_squares_around_the_box(rng):
    boxes = np.array([[10.0, 20.0, 50.0, 40.0], [0.0, 0.0, 8.0, 30.0]])
    w = crop_windows(boxes)
    np.testing.assert_allclose(w[:, 2], [40 * REFINE_CONTEXT, 30 * REFINE_CONTEXT])
    np.testing.assert_allclose(w[:, :2] + w[:, 2:] / 2, [[30, 30], [4, 15]])  # centred on the box
    assert crop_windows(np.array([[5.0, 5.0, 5.0, 5.0]]))[0, 2] == REFINE_CONTEXT  # degenerate: 1 px


def test_deltas_invert(rng):
    boxes = rng.uniform(0, 100, (6, 4))
    boxes[:, 2:] = boxes[:, :2] + rng.uniform(5, 40, (6, 2))
    targets = boxes + rng.normal(0, 3, (6, 4))
    w = crop_windows(boxes)
    d = box_deltas(boxes, targets, w)
    np.testing.assert_allclose(apply_deltas(boxes, d, w), targets, atol=1e-9)
    # Offsets are in crop sides: the same relative move at twice the size gives the same offsets.
    np.testing.assert_allclose(box_deltas(2 * boxes, 2 * targets, crop_windows(2 * boxes)), d, atol=1e-12)
    squashed = apply_deltas(boxes, np.tile([0, 0, -10.0, -10.0], (6, 1)), w)
    assert np.all(squashed[:, 2:] - squashed[:, :2] >= 1.0 - 1e-9)  # never an empty box


@pytest.fixture(scope="module")
def tiny_det():
    torch.manual_seed(0)
    return LiteDetector(head=ProposalHead(width=16), appearance=AppearanceHead(), target=TargetHead(width=16),
                        pretrained=False, min_score=0.0)  # fmt: skip


def _scene(seed: int = 0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 60, (96, 128, 3)).astype(np.uint8)
    img[30:60, 40:80] = (220, 40, 40)
    ref = np.zeros((64, 64, 3), np.uint8)
    ref[16:48, 12:52] = (220, 40, 40)
    return img, ref, (12.0, 16.0, 52.0, 48.0)


def test_refine_inputs_draw_the_candidate_and_the_references_colour(tiny_det):
    img, ref_img, ref_box = _scene()
    ref = tiny_det.reference_features(ref_img, ref_box)
    boxes = np.array([[40.0, 30.0, 80.0, 60.0], [0.0, 0.0, 20.0, 10.0]])
    x, windows = refine_inputs(tiny_det, img, boxes, ref)
    assert x.shape == (2, REFINE_IN_CHANNELS, G, G) and x.dtype == torch.float32
    mask = x[:, -1].numpy()
    # The candidate's longer side is half the crop's: G/2 cells; its shorter side 3/4 of that.
    np.testing.assert_allclose(mask.sum((1, 2)), [G / 2 * G / 2 * 0.75, G / 2 * G / 2 * 0.5], atol=1e-4)
    assert mask[0, G // 2, G // 2] == 1 and mask[0, 0, 0] == 0
    colour = x[0, 71 + 6 + 2].numpy()  # the colour back-projection channel (target_inputs' order)
    assert colour[G // 2, G // 2] > 0.5 > colour[0, 0]  # the red box matches the red reference
    np.testing.assert_allclose(windows[0], [20.0, 5.0, 80.0])


def _toy_items(n: int, seed: int = 0) -> dict:
    """Crops whose target is a bright square: the head must read where it is, and whether it is there."""
    rng = np.random.default_rng(seed)
    x = torch.randn(n, REFINE_IN_CHANNELS, G, G) * 0.1
    cand = np.array([0.25, 0.25, 0.75, 0.75])  # the candidate: the crop's middle half, in crop sides
    deltas, on, ious = np.zeros((n, 4)), np.zeros(n), np.zeros(n)
    for i in range(n):
        if i % 5 == 4:  # no target in this crop
            continue
        s = int(rng.integers(5, 10))
        r, c = (int(v) for v in rng.integers(1, G - s, 2))
        x[i, :8, r : r + s, c : c + s] += 1.0
        t = np.array([c, r, c + s, r + s]) / G
        deltas[i], on[i], ious[i] = t - cand, 1.0, box_iou(t, cand)
    x[:, -1, 4:12, 4:12] = 1.0
    return {"x": x.half(), "deltas": torch.tensor(deltas).float(), "on": torch.tensor(on).float(),
            "iou": torch.tensor(ious).float(), "group": torch.arange(n)}  # fmt: skip


def test_refine_head_learns_where_the_target_is():
    torch.manual_seed(0)
    items = _toy_items(160)
    head, log = train_refine_head(items, steps=300, batch=32, lr=2e-3, val_share=0.2)
    best = next(v for v in log["val"] if v["step"] == log["best_step"])
    assert best["hit_after"] >= 0.8 > best["hit_before"] + 0.2, best
    assert best["cls_acc"] >= 0.9 and log["pairs"] == {"train": 128, "val": 32}


def test_refine_loss_has_gradients_and_ignores_boxes_off_target():
    head = RefineHead(width=16, hidden=32)
    y = head(torch.randn(4, REFINE_IN_CHANNELS, G, G))
    on = torch.tensor([1.0, 0.0, 1.0, 0.0])
    loss, parts = refine_loss(y, torch.randn(4, 4), on)
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in head.parameters())
    # The box loss reads only the candidates on the target.
    d = torch.zeros(4, 4)
    d[[1, 3]] = 100.0
    _, far = refine_loss(y.detach(), d, on)
    d[[1, 3]] = 0.0
    _, near = refine_loss(y.detach(), d, on)
    assert far["box"] == pytest.approx(near["box"]) and set(parts) == {"box", "cls"}


def test_fusion_is_a_logistic_regression_on_both_logits(rng):
    p_rank, p_on = rng.uniform(0.01, 0.99, 50), rng.uniform(0.01, 0.99, 50)
    np.testing.assert_allclose(fuse({}, p_rank, p_on), p_rank * p_on)
    X = fuse_inputs(p_rank, p_on)
    np.testing.assert_allclose(X[:, 0], np.log(p_rank / (1 - p_rank)))
    fusion = {"w": torch.tensor([1.0, 1.0]), "b": torch.tensor(0.0)}
    want = 1 / (1 + (1 - p_rank) * (1 - p_on) / (p_rank * p_on))
    np.testing.assert_allclose(fuse(fusion, p_rank, p_on), want, rtol=1e-5)
    y = (X[:, 1] + 0.1 * rng.normal(size=50) > 0).astype(float)  # only the second stage matters
    fitted = fit_fusion(X, y)
    assert fitted["w"][1] > 3 * abs(float(fitted["w"][0]))


def _shifting_refiner(dx: float, logit: float = 4.0) -> RefineHead:
    """A head that moves every box right by ``dx`` crop sides and calls it on-target."""
    head = RefineHead(width=16, hidden=32)
    with torch.no_grad():
        head.fc[-1].weight.zero_()
        head.fc[-1].bias.copy_(torch.tensor([dx, 0.0, dx, 0.0, logit]))
    return head.eval()


def _refining_detector(tiny_det, refiner, fusion, **overrides) -> LiteDetector:
    """``tiny_det``'s heads and random XFeat with a second stage of ``refiner`` and ``fusion``."""
    det = LiteDetector(head=tiny_det.head, appearance=tiny_det.appearance, target=tiny_det.target,
                       refiner=refiner, fusion=fusion, pretrained=False, min_score=0.0,
                       **overrides)  # fmt: skip
    det.extractor = tiny_det.extractor  # the same random XFeat
    return det


def _shifted(boxes: np.ndarray, dx: float, width: int) -> np.ndarray:
    """What :func:`_shifting_refiner` makes of ``boxes`` ``(N, 4)`` in an image ``width`` px wide."""
    out = apply_deltas(boxes, np.tile([dx, 0, dx, 0], (len(boxes), 1)), crop_windows(boxes))
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, width)
    return out


def test_second_stage_refines_and_reranks_the_best_proposals(tiny_det, tmp_path):
    img, ref_img, ref_box = _scene()
    boxes, feats, _ = tiny_det.proposals(img, None, ref_img, ref_box)
    p = tiny_det.rank(feats)
    order = np.argsort(-p, kind="stable")
    assert len(order) >= 3
    plain = tiny_det(img, reference=ref_img, reference_box=ref_box)
    assert plain.xyxy == tuple(boxes[order[0]])  # no refinement head: the first stage's box
    state = {"refine." + k: v for k, v in _shifting_refiner(0.05).state_dict().items()}
    state["fuse.w"], state["fuse.b"] = torch.tensor([1.0, 0.0]), torch.tensor(0.0)
    refiner, fusion = refine_parts(state)
    assert isinstance(refiner, RefineHead) and set(fusion) == {"w", "b"}
    # The last look off: it would re-rank (and calibrate) the refined boxes among unrefined ones;
    # the outline pre-screen off: it would choose other boxes to refine.
    det = _refining_detector(tiny_det, refiner, fusion, second_stage=3, match_check=0, outline_prescreen=0.0)
    d = det(img, reference=ref_img, reference_box=ref_box)
    want = _shifted(boxes[order[:3]], 0.05, img.shape[1])
    # The three refined boxes lead the proposals; the fusion weighs the first stage alone here.
    got = np.array([q["xyxy"] for q in d.proposals[:3]])
    k = [int(np.abs(want - g).max(1).argmin()) for g in got]
    np.testing.assert_allclose(got, want[k], atol=1e-6)
    assert d.proposals[0]["xyxy"] == list(d.xyxy) and d.source == "detector"
    np.testing.assert_allclose([q["score"] for q in d.proposals[:3]], p[order[:3]][k], rtol=1e-6)
    assert [q["xyxy"] for q in d.proposals[3:]] == [list(b) for b in boxes[order[3 : len(d.proposals)]]]
    # Off: the first stage's answer.
    off = _refining_detector(tiny_det, refiner, fusion, second_stage=0, match_check=0)
    assert off(img, reference=ref_img, reference_box=ref_box).xyxy == plain.xyxy
    # Weights files carry it: refine. and fuse. keys, loaded with the rest.
    path = tmp_path / "det.safetensors"
    full = {"head." + k: v for k, v in ProposalHead().state_dict().items()}
    save_file({**full, **{k: v.contiguous() for k, v in state.items()}}, str(path))
    loaded = LiteDetector(weights=str(path))
    assert isinstance(loaded.refiner, RefineHead) and torch.equal(loaded.fusion["w"], fusion["w"])


def test_by_default_every_reported_candidate_is_refined(tiny_det):
    # The keypoint check re-ranks the best LiteConfig.match_check candidates and the result reports
    # LiteConfig.keep: by default all of them come out of the second stage (refined and re-scored)
    # unless one of the first LiteConfig.second_stage_first is sure (here none is: the fusion weighs
    # the first stage's probabilities, which stay below the threshold).
    cfg = LiteConfig()
    assert cfg.second_stage >= max(cfg.match_check, cfg.keep)
    img, ref_img, ref_box = _scene()
    boxes, feats, _ = tiny_det.proposals(img, None, ref_img, ref_box)
    order = np.argsort(-tiny_det.rank(feats), kind="stable")
    state = {"refine." + k: v for k, v in _shifting_refiner(0.05).state_dict().items()}
    state["fuse.w"], state["fuse.b"] = torch.tensor([1.0, 0.0]), torch.tensor(0.0)
    refiner, fusion = refine_parts(state)
    assert tiny_det.rank(feats).max() < cfg.second_stage_sure
    d = _refining_detector(tiny_det, refiner, fusion)(img, reference=ref_img, reference_box=ref_box)
    k = min(cfg.second_stage, len(order))
    assert len(d.proposals) == min(cfg.keep, len(order)) and k >= len(d.proposals)
    want = _shifted(boxes[order[:k]], 0.05, img.shape[1])
    for q in d.proposals:
        assert np.abs(want - np.array(q["xyxy"])).max(1).min() < 1e-6  # a refined box, not a first-stage one


def _refined_count(d, boxes, order, width: int) -> int:
    """How many of ``d``'s reported candidates, best first, are refined boxes (then none is)."""
    want = _shifted(boxes[order], 0.05, width)
    refined = [bool(np.abs(want - np.array(q["xyxy"])).max(1).min() < 1e-6) for q in d.proposals]
    n = refined.index(False) if False in refined else len(refined)
    assert not any(refined[n:]), refined  # the refined ones lead, the rest keep their order
    return n


def test_second_stage_stops_after_the_first_ones_where_one_is_sure(tiny_det):
    img, ref_img, ref_box = _scene()
    boxes, feats, _ = tiny_det.proposals(img, None, ref_img, ref_box)
    order = np.argsort(-tiny_det.rank(feats), kind="stable")
    assert len(order) >= 6
    state = {"refine." + k: v for k, v in _shifting_refiner(0.05).state_dict().items()}
    for sure in (True, False):
        # The fusion ignores both logits: every refined box gets sigmoid(+-6), sure or not.
        state["fuse.w"], state["fuse.b"] = torch.zeros(2), torch.tensor(6.0 if sure else -6.0)
        refiner, fusion = refine_parts(state)
        cfg = dict(second_stage=6, second_stage_first=2, second_stage_sure=0.9, match_check=0,
                   outline_prescreen=0.0, keep=len(order))  # fmt: skip
        det = _refining_detector(tiny_det, refiner, fusion, **cfg)
        d = det(img, reference=ref_img, reference_box=ref_box)
        assert _refined_count(d, boxes, order, img.shape[1]) == (2 if sure else 6)
        cfg["second_stage_first"] = 0  # all in one batch
        batch_det = _refining_detector(tiny_det, refiner, fusion, **cfg)
        one = batch_det(img, reference=ref_img, reference_box=ref_box)
        assert _refined_count(one, boxes, order, img.shape[1]) == 6
        if not sure:  # both steps taken: the same boxes and scores as one batch
            np.testing.assert_allclose([q["xyxy"] for q in d.proposals], [q["xyxy"] for q in one.proposals],
                                       atol=1e-6)  # fmt: skip
            np.testing.assert_allclose([q["score"] for q in d.proposals], [q["score"] for q in one.proposals],
                                       rtol=1e-9)  # fmt: skip


def test_second_stage_config_is_checked():
    with pytest.raises(ValueError, match="second_stage"):
        LiteConfig(second_stage=-1)
    with pytest.raises(ValueError, match="second_stage_passes"):
        LiteConfig(second_stage_passes=0)
    with pytest.raises(ValueError, match="second_stage_first"):
        LiteConfig(second_stage_first=-1)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="second_stage_sure"):
            LiteConfig(second_stage_sure=bad)


def test_a_broken_refinement_head_is_a_weights_error(tmp_path):
    from dvmcli.errors import WeightsError

    state = {"head." + k: v for k, v in ProposalHead().state_dict().items()}
    good = {"refine." + k: v for k, v in RefineHead(width=16, hidden=32).state_dict().items()}
    good["refine.fc.3.weight"] = torch.zeros(5, 7)  # the wrong shape for a hidden layer of 32
    path = tmp_path / "det.safetensors"
    save_file({**state, **good}, str(path))
    with pytest.raises(WeightsError, match="refinement head does not load"):
        LiteDetector(weights=str(path))
