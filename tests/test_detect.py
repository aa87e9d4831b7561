"""The lite detector: prompt parsing, CenterNet targets and decoding, ranking, and the trained weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from matplotlib import colors as mc
from PIL import Image

from dvmcli.cli import cli
from dvmcli.detect import Detection, get_detector
from dvmcli.detect.heads import AppearanceHead, ProposalHead, TargetHead, decode
from dvmcli.detect.lite import LiteConfig, LiteDetector
from dvmcli.detect.maps import (
    HIST_BINS,
    IN_CHANNELS,
    STRIDE,
    TARGET_IN_CHANNELS,
    best_descriptor_map,
    colour_backprojection,
    colour_backprojections,
    colour_histogram,
    colour_index,
    head_inputs,
    region_histogram,
    target_inputs,
    to_tensor,
)
from dvmcli.detect.prompt import colour_likelihood, colour_table, parse_prompt
from dvmcli.detect.proposals import nms, trained_working_size, working_shape
from dvmcli.detect.ranking import RANK_FEATURES, RANKINGS, rank_features
from dvmcli.eval.metrics import box_iou
from dvmcli.synth.dataset import SynthConfig, synthesise
from dvmcli.train.detector import (
    centernet_targets,
    fit_listwise,
    fit_logistic,
    fit_rankers,
    head_loss,
    train_head,
    train_target_head,
)
from dvmcli.weights import resolve_weights
from tests.conftest import EXAMPLES


# ------------------------------------------------------------------ prompts
def test_prompt_colours_come_from_matplotlibs_tables():
    p = parse_prompt("a dark red mug")
    assert [n for n, _ in p.colours] == ["dark red"] and p.ungrounded == ("mug",)
    np.testing.assert_allclose(p.colours[0][1], mc.to_rgb("xkcd:dark red"))
    p = parse_prompt("Crimson, light blue and GRAY objects")
    assert [n for n, _ in p.colours] == ["crimson", "light blue", "gray"] and p.ungrounded == ()
    np.testing.assert_allclose(p.colours[0][1], mc.to_rgb("xkcd:crimson"))  # XKCD wins over CSS4
    np.testing.assert_allclose(parse_prompt("aliceblue cup").colours[0][1], mc.to_rgb("aliceblue"))
    assert parse_prompt("purple elongated object").ungrounded == ()  # dvm synth's prompts ground fully
    assert parse_prompt(None).colours == () and parse_prompt("tea pot").ungrounded == ("tea", "pot")
    assert len(colour_table()) > 1000


def test_colour_likelihood_separates_named_colours():
    img = np.zeros((4, 8, 3), np.uint8)
    img[:, :4] = (200, 20, 20)
    img[:, 4:] = (20, 40, 200)
    red = colour_likelihood(img, mc.to_rgb("xkcd:red"))
    assert red.shape == (4, 8) and red[:, :4].min() > 0.5 and red[:, 4:].max() < 0.05


# ------------------------------------------------------------ head geometry
def test_centernet_targets_of_one_box():
    lab = np.zeros((64, 96), np.uint8)
    lab[8:40, 16:48] = 3  # 32x32 px box, cells of 8 px on a (8, 12) grid
    t = centernet_targets(lab, 8, 12)
    assert t["centres"].tolist() == [[3, 4]]  # centre (32, 24) px = cell (row 3, col 4)
    assert t["heat"][3, 4] == 1.0 and t["heat"].max() == 1.0 and (t["heat"] >= 1).sum() == 1
    np.testing.assert_allclose(t["size"], np.log([[4.0, 4.0]]), atol=1e-6)
    np.testing.assert_allclose(t["offset"], [[0.01, 0.01]], atol=1e-6)  # on a cell corner: clamped from 0
    assert t["fg"][1:5, 2:6].min() == 1.0 and t["fg"][6:, :].max() == 0.0


def test_decode_inverts_the_targets():
    out = torch.full((6, 10, 10), -10.0)
    out[0, 4, 6] = 5.0  # one peak
    out[1, 4, 6] = 0.0  # offset 0.5 cell in x
    out[2, 4, 6] = 0.0  # and in y
    out[3, 4, 6] = float(np.log(4.0))  # 4 cells wide
    out[4, 4, 6] = float(np.log(2.0))  # 2 cells high
    boxes, scores = decode(out, k=5, min_peak=0.5)
    assert len(boxes) == 1 and scores[0] > 0.99
    np.testing.assert_allclose(
        boxes[0], [(6.5 - 2) * 8, (4.5 - 1) * 8, (6.5 + 2) * 8, (4.5 + 1) * 8], atol=1e-5
    )


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30]], float)
    assert nms(boxes, np.array([0.5, 0.9, 0.1]), 0.6) == [1, 2]


def test_working_shape_is_a_multiple_of_32():
    assert working_shape(640, 480, 320) == (320, 256) and working_shape(100, 300, 320) == (96, 320)


def test_head_learns_a_box():
    torch.manual_seed(0)
    lab = np.zeros((128, 128), np.uint8)
    lab[40:88, 24:72] = 1
    t = centernet_targets(lab, 16, 16)
    x = torch.randn(4, IN_CHANNELS, 16, 16) * 0.1
    x[:, :, 5:11, 3:9] += 1.0  # the object's cells look different
    cache = {"inputs": x.half(), "targets": [t] * 4}
    head, log = train_head(cache, steps=150, batch=3, lr=5e-3, val_share=0.25)
    with torch.no_grad():
        boxes, _ = decode(head(x[:1])[0], 1, 0.0)
    iou = box_iou(boxes[0], [24, 40, 72, 88])
    assert iou > 0.5, (boxes[0], iou)
    assert log["val"][-1]["focal"] < 1.0


def test_head_loss_has_gradients_everywhere():
    head = ProposalHead(width=16)
    lab = np.zeros((64, 64), np.uint8)
    lab[10:30, 20:50] = 1
    loss, parts = head_loss(head(torch.randn(2, IN_CHANNELS, 8, 8)), [centernet_targets(lab, 8, 8)] * 2)
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in head.parameters())
    assert set(parts) >= {"focal", "offset", "size", "fg"}


def test_logistic_fit_recovers_a_separating_direction(rng):
    X = rng.normal(size=(400, len(RANK_FEATURES)))
    y = (X[:, 2] - 0.5 * X[:, 0] + 0.1 * rng.normal(size=400) > 0).astype(float)
    w, b = fit_logistic(X, y)
    assert w[2] > 2 and w[0] < -1 and abs(b) < 1
    rankers = fit_rankers(X, y)
    for name, used in RANKINGS.items():
        unused = [i for i, f in enumerate(RANK_FEATURES) if f not in used]
        assert torch.all(rankers[f"{name}.w"][unused] == 0)


# ------------------------------------------------------- the target head
def test_best_descriptor_map_is_each_cells_best_cosine(rng):
    desc = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(64, 5, 6))).float(), dim=0)
    ref = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(7, 64))).float(), dim=1)
    got = best_descriptor_map(desc, ref)
    want = np.array([[max(float(r @ desc[:, i, j]) for r in ref) for j in range(6)] for i in range(5)])
    assert got.shape == (1, 5, 6)
    np.testing.assert_allclose(got[0].numpy(), want, atol=1e-5)
    assert torch.equal(best_descriptor_map(desc, ref[:0]), torch.zeros(1, 5, 6))


def test_best_descriptor_map_of_a_batch_is_each_items(rng):
    desc = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(3, 64, 4, 5))).float(), dim=1)
    ref = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(9, 64))).float(), dim=1)
    got = best_descriptor_map(desc, ref)
    assert got.shape == (3, 1, 4, 5)
    for i in range(3):
        torch.testing.assert_close(got[i], best_descriptor_map(desc[i], ref), atol=1e-6, rtol=0)
    assert torch.equal(best_descriptor_map(desc, ref[:0]), torch.zeros(3, 1, 4, 5))


def test_colour_backprojections_of_a_batch_are_each_images(rng):
    imgs = rng.integers(0, 256, size=(4, 32, 48, 3), dtype=np.uint8)
    imgs[1, :, :20] = (200, 40, 40)  # one image with a large patch of one colour
    ref = colour_histogram(imgs[1, :16, :16], rng.random((16, 16)))
    got = colour_backprojections(imgs, ref)
    assert got.shape == (4, 4, 6) and got.dtype == np.float32
    for i in range(4):
        np.testing.assert_allclose(got[i], colour_backprojection(imgs[i], ref), atol=1e-6)


def test_colour_backprojection_marks_the_references_colours():
    img = np.zeros((16, 32, 3), np.uint8)
    img[:, :16] = (220, 30, 30)
    img[:, 16:] = (30, 40, 220)
    ref = np.full((8, 8, 3), (220, 30, 30), np.uint8)
    bp = colour_backprojection(img, colour_histogram(ref, np.ones((8, 8))))
    assert bp.shape == (2, 4) and bp.dtype == np.float32
    # Red is all of the reference and half of the image: ratio 1 / (1 + 0.5); blue is not in the reference.
    np.testing.assert_allclose(bp[:, :2], 2 / 3, atol=1e-4)
    np.testing.assert_allclose(bp[:, 2:], 0.0, atol=1e-6)


def test_colour_index_is_the_hsv_bin_by_its_definition():
    import cv2

    # Every 8-bit RGB colour whose channels are multiples of 3, plus pure black, white and greys.
    v = np.arange(0, 256, 3, dtype=np.uint8)
    rgb = np.stack(np.meshgrid(v, v, v, indexing="ij"), -1).reshape(-1, 1, 3)
    rgb = np.concatenate([rgb, np.repeat(np.arange(256, dtype=np.uint8), 3).reshape(-1, 1, 3)])
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.int64)
    hb, sb, vb = HIST_BINS
    want = (hsv[..., 0] * hb // 180) * sb * vb + (hsv[..., 1] * sb // 256) * vb + hsv[..., 2] * vb // 256
    got = colour_index(rgb)
    assert got.dtype == np.int64 and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert set(np.unique(got)) == set(range(hb * sb * vb))  # every bin reached


def test_region_histogram_of_a_whole_images_index_is_the_crops_histogram(rng):
    # The detector converts the working image's colours once and reads each box's histogram
    # from a slice of it: the same numbers as converting the box's crop.
    img = rng.integers(0, 256, size=(40, 56, 3), dtype=np.uint8)
    w = rng.random((40, 56))
    index = colour_index(img)
    assert index.shape == (40, 56) and index.min() >= 0 and index.max() < 8 * 3 * 3
    for y0, y1, x0, x1 in ((0, 40, 0, 56), (5, 17, 9, 30), (39, 40, 55, 56)):
        want = colour_histogram(img[y0:y1, x0:x1], w[y0:y1, x0:x1])
        np.testing.assert_array_equal(region_histogram(index[y0:y1, x0:x1], w[y0:y1, x0:x1]), want)
        assert want.sum() == pytest.approx(1.0)
    np.testing.assert_array_equal(colour_backprojection(img, want, index), colour_backprojection(img, want))


def test_target_inputs_carry_the_references_cosine(rng):
    B, D, h, w = 2, 64, 4, 5
    inp, out = torch.randn(B, IN_CHANNELS, h, w), torch.randn(B, 6, h, w)
    app = torch.randn(B, D, h, w)
    emb = torch.nn.functional.normalize(torch.randn(B, D), dim=1)
    x = target_inputs(inp, out, app, emb, torch.rand(B, 1, h, w), torch.rand(B, 1, h, w))
    assert x.shape == (B, TARGET_IN_CHANNELS, h, w)
    cos = (torch.nn.functional.normalize(app, dim=1) * emb[:, :, None, None]).sum(1)
    torch.testing.assert_close(x[:, IN_CHANNELS + 6], cos)
    assert TargetHead(width=16)(x).shape == (B, 6, h, w)


def test_target_head_learns_which_object_is_the_reference():
    """Two identical-looking blobs per scene; only the reference's correlation says which is the
    target. The head must learn to follow it (held-out peak on the target)."""
    torch.manual_seed(0)
    g = 16
    scenes, items = [], []
    rng = np.random.default_rng(0)
    for s in range(24):
        x = torch.randn(IN_CHANNELS, g, g) * 0.1
        spots = [(int(rng.integers(2, 6)), int(rng.integers(2, 6))), (int(rng.integers(10, 14)),
                 int(rng.integers(10, 14)))]  # fmt: skip
        for r, c in spots:
            x[:, r - 1 : r + 2, c - 1 : c + 2] += 1.0
        scenes.append(x)
        for r, c in spots:
            lab = np.zeros((g * 8, g * 8), np.uint8)
            lab[(r - 1) * 8 : (r + 2) * 8, (c - 1) * 8 : (c + 2) * 8] = 1
            best = torch.zeros(1, g, g)
            best[0, r - 1 : r + 2, c - 1 : c + 2] = 1.0  # the reference matches this blob only
            items.append({"index": 2 * s, "emb": torch.nn.functional.normalize(torch.ones(64), dim=0),
                          "best": best.half(), "colour": torch.zeros(1, g, g).half(),
                          "targets": centernet_targets(lab, g, g)})  # fmt: skip
    inputs = torch.stack([v for x in scenes for v in (x, x)]).half()  # (full, zoom) per scene, as cached
    det = LiteDetector(head=ProposalHead(width=16), appearance=AppearanceHead(), pretrained=False)
    head, log = train_target_head(det, items, inputs, steps=200, batch=8, lr=5e-3, val_share=0.25)
    assert log["val"][-1]["peak_hit"] >= 0.8, log["val"]
    assert log["pairs"]["val"] >= 2 and log["best_step"] in {v["step"] for v in log["val"]}


def test_rankers_fitted_before_new_features_weigh_them_zero():
    old = {"both.w": torch.ones(len(RANK_FEATURES) - 2), "both.b": torch.tensor(0.5)}
    det = LiteDetector(head=ProposalHead(width=16), ranker=old, pretrained=False)
    assert det.ranker["both.w"].shape == (len(RANK_FEATURES),) and det.ranker["both.w"][-2:].sum() == 0
    feats = np.zeros((1, len(RANK_FEATURES)))
    feats[0, -2:] = 100.0
    np.testing.assert_allclose(det.rank(feats, "both"), 1 / (1 + np.exp(-0.5)))


def test_listwise_rankers_pick_each_images_best_proposal(rng):
    """Per image, the target is the proposal with the highest 'target' feature, on an image-dependent
    offset that a pointwise threshold cannot follow; the listwise network ranks it first."""
    F_ = len(RANK_FEATURES)
    X, ious, groups = [], [], []
    for g in range(150):
        n = 8
        f = rng.normal(size=(n, F_))
        f[:, RANK_FEATURES.index("target")] += rng.normal(scale=3.0)  # the image's offset
        best = int(np.argmax(f[:, RANK_FEATURES.index("target")]))
        iou = np.full(n, 0.1)
        iou[best] = 0.8
        X.append(f), ious.append(iou), groups.append(np.full(n, g))
    X, ious, groups = np.concatenate(X), np.concatenate(ious), np.concatenate(groups)
    m = fit_listwise(X, ious, groups, hidden=8, steps=200)
    assert m["w1"].shape == (8, F_) and m["b1"].shape == (8,) and m["w2"].shape == (8,)
    rk = fit_rankers(X, (ious >= 0.5).astype(float), groups, ious, hidden=8, ensemble=2)
    det = LiteDetector(head=ProposalHead(width=16), ranker=rk, pretrained=False)
    top = [int(np.argmax(det.rank(X[groups == g], "reference"))) == int(np.argmax(ious[groups == g]))
           for g in range(150)]  # fmt: skip
    assert np.mean(top) > 0.9
    p = det.rank(X, "both")
    assert np.all((p > 0) & (p < 1))
    for name, used in RANKINGS.items():
        unused = [i for i, f in enumerate(RANK_FEATURES) if f not in used]
        assert rk[f"{name}.w1"].shape == (16, F_) and torch.all(rk[f"{name}.w1"][:, unused] == 0)


def test_config_and_registry_validate():
    with pytest.raises(ValueError, match="valid: both, prompt, reference"):
        LiteConfig(ranking="nope")
    with pytest.raises(ValueError, match="valid names: foundation, full-image, given, lite"):
        get_detector("nope")


# --------------------------------------------------------- trained weights
@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """A few cluttered test-split scenes (unseen objects) and their detector pairs."""
    out = tmp_path_factory.mktemp("scenes")
    synthesise(out, SynthConfig(split="test", objects=8, views=2, pairs_per_object=1, size=128, scenes=8,
                                seed=3, workers=1))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def lite():
    return get_detector("lite")


def _pairs(folder):
    return [json.loads(x) for x in (folder / "scene_pairs.jsonl").read_text().splitlines() if x.strip()]


def test_scene_pairs_are_consistent(scenes):
    pairs = _pairs(scenes)
    gts = {json.loads(x)["id"]: json.loads(x) for x in (scenes / "scene_gt.jsonl").read_text().splitlines()}
    views = [json.loads(x) for x in (scenes / "views.jsonl").read_text().splitlines()]
    assert len(pairs) >= 10
    for p in pairs:
        g = gts[p["id"]]
        ref = next(v for v in views if v["image"] == p["ref"])
        assert ref["object"] == p["object"] and ref["prompt"] == p["prompt"]  # one appearance per object
        Rr = np.asarray(p["ref_rotation"])
        Rq = np.asarray(g["R_delta"]) @ Rr
        np.testing.assert_allclose(Rq @ Rq.T, np.eye(3), atol=1e-9)
        lab = np.asarray(Image.open(scenes / p["query"].replace(".png", "_labels.png")))
        assert lab.max() >= 1 and g["bbox"] == p["bbox"]


def test_lite_finds_unseen_objects_in_clutter(scenes, lite):
    """The bundled weights on fresh test-split scenes (unseen objects): the reference re-ranking
    finds more targets than the prompt ranking alone (300 pairs, README: 0.83 vs 0.34)."""
    hits = {"both": [], "prompt": []}
    for p in _pairs(scenes):
        q = np.asarray(Image.open(scenes / p["query"]).convert("RGB"))
        ref = np.asarray(Image.open(scenes / p["ref"]).convert("RGB"))
        d = lite(q, prompt=p["prompt"], reference=ref, reference_box=p["ref_bbox"])
        assert isinstance(d, Detection) and d.proposals
        if d.source == "detector":  # else the best proposal was below LiteConfig.min_score
            assert d.proposals[0]["xyxy"] == list(d.xyxy)
        hits["both"].append(d.source == "detector" and box_iou(d.xyxy, p["bbox"]) >= 0.5)
        boxes, feats, _ = lite.proposals(q, p["prompt"], ref, p["ref_bbox"])
        best = boxes[int(np.argmax(lite.rank(feats, "prompt")))]
        hits["prompt"].append(box_iou(best, p["bbox"]) >= 0.5)
    both, prompt = np.mean(hits["both"]), np.mean(hits["prompt"])
    assert both >= 0.35 and both > prompt + 0.1, (both, prompt)


def test_target_peaks_are_kept_beside_the_proposal_cap(scenes):
    """The target head's peaks join the proposals beyond max_proposals: two head peaks and up to
    four target peaks, never more, and more than two on a cluttered scene."""
    counts = []
    for p in _pairs(scenes)[:6]:
        q = np.asarray(Image.open(scenes / p["query"]).convert("RGB"))
        ref = np.asarray(Image.open(scenes / p["ref"]).convert("RGB"))
        n = {}
        for t in (0, 4):
            det = LiteDetector(max_proposals=2, target_proposals=t, refine=False)
            n[t] = len(det.proposals(q, None, ref, p["ref_bbox"])[0])
        assert n[0] <= 2 and n[4] <= 6, n
        counts.append(n[4])
    assert max(counts) > 2, counts


def test_reference_cell_matching_features_follow_their_definition(scenes, lite):
    """The chamfer and mutual ranking inputs (one product of every query cell with the reference's
    cells, shared by all boxes) equal their definition box by box: the mean over the reference's
    cells of the best cosine among the box's cells, and the share of reference cells whose best box
    cell picks them back at a cosine above 0.7."""
    p = _pairs(scenes)[0]
    work = np.asarray(Image.open(scenes / p["query"]).convert("RGB").resize((128, 96)))
    ref = lite.reference_features(np.asarray(Image.open(scenes / p["ref"]).convert("RGB")), p["ref_bbox"])
    with torch.no_grad():
        inp = head_inputs(lite.extractor, to_tensor(work))
        out = lite.head(inp)[0]
    boxes = np.array([[0, 0, 128, 96], [10.5, 4, 60, 50], [70, 30, 127.5, 95], [40, 40, 41, 41],
                      [0, 60, 30, 96]])  # fmt: skip
    feats = rank_features(work, inp, out, boxes, np.full(len(boxes), 0.5), None, ref)
    desc = inp[0, :64]
    for b, f in zip(boxes, feats, strict=True):
        x0, y0 = int(np.floor(b[0])), int(np.floor(b[1]))
        x1, y1 = max(int(np.ceil(b[2])), x0 + 1), max(int(np.ceil(b[3])), y0 + 1)
        c0, r0 = x0 // STRIDE, y0 // STRIDE
        c1, r1 = max(c0 + 1, -(-x1 // STRIDE)), max(r0 + 1, -(-y1 // STRIDE))
        side = max(b[2] - b[0], b[3] - b[1])
        rs = min(ref.scales, key=lambda s: abs(np.log(max(side, 1.0) / s.object_px)))
        sim = rs.cells @ desc[:, r0:r1, c0:c1].flatten(1)
        best, nn_q = sim.max(1)
        back = sim.argmax(0)[nn_q] == torch.arange(len(rs.cells))
        assert f[RANK_FEATURES.index("chamfer")] == pytest.approx(float(best.mean()), abs=1e-6)
        mutual = float((back & (best > 0.7)).float().mean())
        assert f[RANK_FEATURES.index("mutual")] == pytest.approx(mutual, abs=1e-6)


def test_box_sum_ranking_features_follow_their_definition(scenes, lite):
    """The fill, coverage, colour, similarity and appearance inputs (read from summed-area tables)
    equal their definitions box by box."""
    import cv2
    import torch.nn.functional as F

    from dvmcli.detect.heads import pool_embedding
    from dvmcli.detect.prompt import colour_likelihood

    p = _pairs(scenes)[0]
    work = np.asarray(Image.open(scenes / p["query"]).convert("RGB").resize((128, 96)))
    ref = lite.reference_features(np.asarray(Image.open(scenes / p["ref"]).convert("RGB")), p["ref_bbox"])
    like = colour_likelihood(work, (0.8, 0.2, 0.2))
    with torch.no_grad():
        inp = head_inputs(lite.extractor, to_tensor(work))
        out = lite.head(inp)[0]
        app = lite.appearance(inp)[0]
    boxes = np.array([[0, 0, 128, 96], [10.5, 4, 60, 50], [70, 30, 127.5, 95], [40, 40, 41, 41],
                      [-5, 60, 30, 100]])  # fmt: skip
    feats = rank_features(work, inp, out, boxes, np.full(len(boxes), 0.5), like, ref, app=app)
    fg = torch.sigmoid(out[5])
    fg_px = cv2.resize(fg.numpy(), (128, 96), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    desc = inp[0, :64]
    col = {k: RANK_FEATURES.index(k) for k in ("fill", "coverage", "colour", "similarity", "appearance")}
    for b, f in zip(boxes, feats, strict=True):
        x0, y0 = int(np.clip(np.floor(b[0]), 0, 127)), int(np.clip(np.floor(b[1]), 0, 95))
        x1, y1 = int(np.clip(np.ceil(b[2]), x0 + 1, 128)), int(np.clip(np.ceil(b[3]), y0 + 1, 96))
        inside = fg_px[y0:y1, x0:x1].sum()
        ex, ey = (x1 - x0) // 4 + 1, (y1 - y0) // 4 + 1
        around = fg_px[max(y0 - ey, 0) : y1 + ey, max(x0 - ex, 0) : x1 + ex].sum()
        assert f[col["fill"]] == pytest.approx(inside / ((x1 - x0) * (y1 - y0)), rel=1e-5)
        assert f[col["coverage"]] == pytest.approx(inside / around, rel=1e-5)
        wpx = fg_px[y0:y1, x0:x1] + 1e-3
        assert f[col["colour"]] == pytest.approx((like[y0:y1, x0:x1] * wpx).sum() / wpx.sum(), rel=1e-5)
        c0, r0 = x0 // STRIDE, y0 // STRIDE
        c1, r1 = max(c0 + 1, -(-x1 // STRIDE)), max(r0 + 1, -(-y1 // STRIDE))
        side = max(b[2] - b[0], b[3] - b[1])
        rs = min(ref.scales, key=lambda s: abs(np.log(max(side, 1.0) / s.object_px)))
        weights = fg[r0:r1, c0:c1].flatten() + 1e-3
        mean = F.normalize((desc[:, r0:r1, c0:c1].flatten(1) * weights).sum(1), dim=0)
        assert f[col["similarity"]] == pytest.approx(float(mean @ rs.mean), abs=1e-5)
        fr = fg[r0:r1, c0:c1]
        pooled = pool_embedding(app[:, r0:r1, c0:c1], fr * (fr > 0.5) + 1e-4)
        assert f[col["appearance"]] == pytest.approx(float(pooled @ rs.embedding), abs=1e-5)


def test_ranking_uses_the_reference(scenes, lite):
    """Each proposal's similarity: higher for the proposal on the target than on the others, mostly."""
    wins = []
    for p in _pairs(scenes)[:12]:
        q = np.asarray(Image.open(scenes / p["query"]).convert("RGB"))
        ref = np.asarray(Image.open(scenes / p["ref"]).convert("RGB"))
        boxes, feats, _ = lite.proposals(q, p["prompt"], ref, p["ref_bbox"])
        ious = np.array([box_iou(b, p["bbox"]) for b in boxes])
        if ious.max() < 0.5 or (ious < 0.3).sum() == 0:
            continue
        sim = feats[:, RANK_FEATURES.index("similarity")]
        wins.append(sim[ious.argmax()] > np.median(sim[ious < 0.3]))
    assert len(wins) >= 5 and np.mean(wins) >= 0.7, wins


def test_detector_warns_about_words_it_cannot_ground(lite):
    img = np.asarray(Image.open(EXAMPLES / "duck" / "query.png").convert("RGB"))
    d = lite(img, prompt="rubber duck")
    assert any("'rubber', 'duck'" in w for w in d.warnings)
    assert any("no reference" in w for w in d.warnings)


def test_a_whole_reference_keeps_the_whole_query_unless_a_box_is_sure():
    """With no reference box (an object-centred photo), a box is used only if it is both more like the
    reference than the whole query and scored at least LiteConfig.whole_image_min_score."""
    ref = np.asarray(Image.open(EXAMPLES / "duck" / "ref.png").convert("RGB"))
    q = np.asarray(Image.open(EXAMPLES / "duck" / "query.png").convert("RGB"))
    never = LiteDetector(whole_image_margin=-1.0, whole_image_min_score=1.01)
    d = never(q, reference=ref)
    assert d.source == "full-image" and any(
        "score" in w and "the whole query was used" in w for w in d.warnings
    )
    always = LiteDetector(whole_image_margin=-1.0, whole_image_min_score=0.0)
    d = always(q, reference=ref)
    assert d.source == "detector" and d.xyxy == tuple(d.proposals[0]["xyxy"])


def test_a_degenerate_image_falls_back_to_the_whole_image(lite):
    d = lite(np.full((64, 80, 3), 128, np.uint8), reference=np.full((64, 64, 3), 128, np.uint8))
    if d.source == "full-image":
        assert d.xyxy == (0.0, 0.0, 80.0, 64.0) and d.warnings
    else:  # a flat grey image may still hold a weak proposal; then it lies inside the image
        assert 0 <= d.xyxy[0] < d.xyxy[2] <= 80 and 0 <= d.xyxy[1] < d.xyxy[3] <= 64


def test_estimate_without_a_box_detects_and_reports_both_scores(tmp_path):
    duck = EXAMPLES / "duck"
    out = tmp_path / "r.json"
    r = CliRunner().invoke(cli, ["estimate", str(duck / "ref.png"), str(duck / "query.png"), "--K",
                                 str(duck / "K.json"), "--prompt", "duck", "--ref-bbox", "114,44,237,172",
                                 "--features", "xfeat", "-o", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["model"]["detector"] == "lite" and d["bbox"]["source"] in ("detector", "full-image")
    assert "proposals" in d["bbox"] and isinstance(d["bbox"]["similarity"], float)
    gt = json.loads((duck / "gt.json").read_text())
    assert box_iou(d["bbox"]["xyxy"], gt["bbox"]) > 0.5
    png = tmp_path / "o.png"
    r = CliRunner().invoke(cli, ["viz", str(out), "-o", str(png), "--proposals"])
    assert r.exit_code == 0, r.output
    plain = tmp_path / "p.png"
    assert CliRunner().invoke(cli, ["viz", str(out), "-o", str(plain)]).exit_code == 0
    assert not np.array_equal(np.asarray(Image.open(png)), np.asarray(Image.open(plain)))


@pytest.mark.parametrize(
    ("extra", "msg"),
    [
        (["--ranking", "nope"], "Invalid value for '--ranking'"),
        (
            ["--ranking", "prompt", "--detector", "full-image"],
            "not apply to the 'full-image' detector (only to: foundation, lite)",
        ),
        (["--second-stage", "-1"], "Invalid value for '--second-stage'"),
        (
            ["--second-stage", "2", "--detector", "foundation"],
            "not apply to the 'foundation' detector (only to: lite)",
        ),
        (["--match-check", "-1"], "Invalid value for '--match-check'"),
        (
            ["--match-check", "3", "--detector", "full-image"],
            "not apply to the 'full-image' detector (only to: lite)",
        ),
        (["--detector-weights", "missing.safetensors"], "not found"),
        (["--detector-weights", "dvmnet-lite-wip"], "not lite-detector weights"),
    ],
)
def test_detector_options_are_checked(extra, msg):
    duck = EXAMPLES / "duck"
    r = CliRunner().invoke(cli, ["estimate", str(duck / "ref.png"), str(duck / "query.png"), *extra])
    assert r.exit_code == 2 and msg in r.output, r.output


def test_eval_compares_detected_and_given_boxes(scenes, tmp_path):
    rep = tmp_path / "rep.json"
    r = CliRunner().invoke(cli, ["eval", "--pairs", str(scenes / "scene_pairs.jsonl"), "--gt",
                                 str(scenes / "scene_gt.jsonl"), "--compare-boxes", "--limit", "4",
                                 "--features", "xfeat", "-o", str(rep)])  # fmt: skip
    assert r.exit_code == 0, r.output
    d = json.loads(rep.read_text())
    assert d["detection"]["n"] == 4 and 0 <= d["detection"]["hit_rate@0.5"] <= 1
    assert d["detection"]["recall@1"] == d["detection"]["hit_rate@0.5"] <= d["detection"]["recall@10"]
    assert sum(b["n"] for b in d["detection"]["by_size_px"].values()) == 4
    assert d["given_boxes"]["method"]["n"] == 4 and d["translation_direction_deg"]["n"] == 4
    assert "hit rate" in r.output


def test_train_detector_cli_writes_loadable_weights(scenes, tmp_path):
    out = tmp_path / "det.safetensors"
    args = ["--steps", "5", "--batch", "4", "--rank-pairs", "6", "--app-steps", "5", "--app-pairs", "6",
            "--target-steps", "5", "--target-pairs", "6", "--refine-steps", "5",
            "--refine-pairs", "6", "--verify-steps", "3", "--verify-pairs", "6"]  # fmt: skip
    r = CliRunner().invoke(cli, ["train-detector", str(scenes), "-o", str(out), *args])
    assert r.exit_code == 0, r.output
    det = LiteDetector(weights=str(out))
    assert det.weights_name == "det.safetensors" and len(det.sha256) == 64
    assert "both.w1" in det.ranker or "both.w" in det.ranker  # listwise unless no proposal hit
    assert det.appearance is not None and det.similarity_index == RANK_FEATURES.index("appearance")
    assert det.target is not None and det.refiner is not None and set(det.fusion) == {"w", "b"}
    assert det.verifier is not None and det.fusion["w"].numel() == 3  # the fusion weighs the verifier
    p = _pairs(scenes)[0]
    q = np.asarray(Image.open(scenes / p["query"]).convert("RGB"))
    ref = np.asarray(Image.open(scenes / p["ref"]).convert("RGB"))
    boxes, feats, _ = det.proposals(q, p["prompt"], ref, p["ref_bbox"])
    t_iou = feats[:, RANK_FEATURES.index("target_iou")]
    assert len(boxes) and np.all((t_iou > 0) & (t_iou <= 1))  # the target head's features are filled in
    again = tmp_path / "again.safetensors"  # rankers only, the heads kept
    r = CliRunner().invoke(cli, ["train-detector", str(scenes), "-o", str(again), "--steps", "0",
                                 "--app-steps", "0", "--target-steps", "0", "--rank-pairs", "6",
                                 "--init", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    from safetensors.torch import load_file

    a, b = load_file(out), load_file(again)
    assert any(k.startswith("tgt.") for k in a)
    assert any(k.startswith("refine.") for k in b)  # the refinement head kept from --init
    assert any(k.startswith("verify.") for k in b)  # and the verifier
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith(("rank.", "fuse.")))
    r = CliRunner().invoke(cli, ["train-detector", str(tmp_path), "-o", str(out)])
    assert r.exit_code == 2 and "not a `dvm synth --scenes` folder" in r.output


def test_reference_without_box_is_found_from_the_prompt(scenes):
    """A scene as the reference: not an object-centred crop, so the detector crops it (and says so)."""
    from dvmcli.api import Estimator

    p = _pairs(scenes)[0]
    est = Estimator.from_pretrained(features="xfeat", ref_detection="auto")  # the CLI's --detect-ref
    res = est(scenes / p["query"], scenes / p["query"], prompt=p["prompt"], K=p["K"], K_ref=p["K"])
    x0, y0, x1, y1 = res.ref_bbox.xyxy
    assert res.ref_bbox.source == "detector" and (x1 - x0) * (y1 - y0) < 0.5 * 256 * 256
    assert any("found the object in the reference" in w for w in res.warnings)
    # a second pair of that reference finds it again from the cache: the same box and warning
    calls = []
    lite = est.detector("lite")
    est.detectors.built["lite"] = lambda img, **kw: calls.append(kw) or lite(img, **kw)
    again = est(scenes / p["query"], scenes / p["query"], prompt=p["prompt"], K=p["K"], K_ref=p["K"])
    assert again.ref_bbox == res.ref_bbox and again.warnings == res.warnings
    assert [c.get("reference") is None for c in calls] == [False]  # only the query was detected
    est(scenes / p["query"], scenes / p["query"], prompt="blue", K=p["K"], K_ref=p["K"])
    assert [c.get("reference") is None for c in calls] == [False, True, False]  # another prompt
    # an array reference (no file to key it by) is recognised by its pixels
    from dvmcli.io.images import load_image

    arr = load_image(scenes / p["query"])
    calls.clear()
    for _ in range(2):
        est(arr.copy(), scenes / p["query"], prompt=p["prompt"], K=p["K"], K_ref=p["K"])
    assert [c.get("reference") is None for c in calls] == [True, False, False]
    never = Estimator.from_pretrained(
        features="xfeat"
    )  # the default: a reference without a box is used whole
    res = never(scenes / p["query"], scenes / p["query"], prompt=p["prompt"], K=p["K"], K_ref=p["K"])
    assert res.ref_bbox.source == "full-image"


def test_detect_ref_flag_searches_the_reference(scenes):
    p = _pairs(scenes)[0]
    scene = str(scenes / p["query"])
    base = ["estimate", scene, scene, "--prompt", p["prompt"], "--features", "xfeat"]
    r = CliRunner().invoke(cli, [*base, "--detect-ref"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["ref_bbox"]["source"] == "detector"
    assert any("found the object in the reference" in w for w in d["warnings"])
    d = json.loads(CliRunner().invoke(cli, base).stdout)
    assert d["ref_bbox"]["source"] == "full-image"


def test_detector_runs_at_the_working_size_its_weights_were_trained_at(scenes, tmp_path):
    out = tmp_path / "w256.safetensors"
    cache = tmp_path / "cache.pt"
    args = ["--steps", "3", "--batch", "4", "--rank-pairs", "4", "--app-steps", "3", "--app-pairs", "4",
            "--target-steps", "0", "--working-size", "256", "--cache", str(cache)]  # fmt: skip
    r = CliRunner().invoke(cli, ["train-detector", str(scenes), "-o", str(out), *args])
    assert r.exit_code == 0, r.output
    assert trained_working_size(out) == 256 and trained_working_size(tmp_path / "missing") is None
    assert LiteDetector(weights=str(out)).working_size == 256
    assert LiteDetector(weights=str(out), working_size=384).working_size == 384  # the config wins
    bundled = get_detector("lite")  # the bundled file's own size (320 for a file that does not say)
    assert bundled.working_size == (trained_working_size(resolve_weights("detector-lite").path) or 320)
    assert torch.load(cache, weights_only=False)["inputs"].shape[-1] == 256 // 8
    # A cache made at another size is refused, not silently mixed.
    r = CliRunner().invoke(cli, ["train-detector", str(scenes), "-o", str(tmp_path / "x.safetensors"),
                                 *args[:-4], "--working-size", "320", "--cache", str(cache)])  # fmt: skip
    assert r.exit_code == 2 and "cached at 256 px" in r.output


def test_a_query_larger_than_the_working_size_runs_at_its_own_size_up_to_the_cap():
    det = LiteDetector(working_size=448)  # max_working_size 576 by default
    assert det.size_for(256, 256) == 448  # a small query is enlarged to the working size, no more
    assert det.size_for(500, 300) == 500 and det.size_for(640, 480) == 576 and det.size_for(480, 4000) == 576
    fixed = LiteDetector(working_size=448, max_working_size=None)
    assert fixed.size_for(640, 480) == 448 and fixed.size_for(100, 80) == 448
    assert LiteDetector(working_size=640, max_working_size=576).size_for(1000, 800) == 640  # never below it
    with pytest.raises(ValueError, match="max_working_size must be at least 64"):
        LiteConfig(max_working_size=32)


def test_outline_prescreen_lets_the_references_outline_into_the_second_stage():
    import cv2

    rng = np.random.default_rng(4)
    tri = np.array([[10, 80], [48, 12], [86, 80]], np.int32)
    ref = np.zeros((96, 96, 3), np.uint8)
    cv2.fillPoly(ref, [tri], (255, 255, 255))
    query = np.zeros((120, 320, 3), np.uint8)
    cv2.fillPoly(query, [tri + (10, 10)], (255, 255, 255))  # the reference's outline at box 0
    query[10:100, 120:210] = rng.integers(0, 256, (90, 90, 3), dtype=np.uint8)  # clutter at boxes 1, 2
    query[10:100, 220:310] = rng.integers(0, 256, (90, 90, 3), dtype=np.uint8)
    boxes = np.array([[15.0, 17, 101, 95], [120, 10, 210, 100], [220, 10, 310, 100]])
    p, order = np.array([0.2, 0.9, 0.8]), np.array([1, 2, 0])
    ref_box = (5.0, 7.0, 91.0, 85.0)
    screened = LiteDetector(second_stage=1, outline_prescreen=20.0)
    assert screened.prescreen(query, ref, ref_box, boxes, p, order)[0] == 0
    # Off, with every proposal refined anyway, or without a second stage, the first stage's order stands.
    headless = LiteDetector(second_stage=1, outline_prescreen=20.0)
    headless.refiner = None
    off = LiteDetector(second_stage=1, outline_prescreen=0.0)
    for det in (off, LiteDetector(second_stage=3, outline_prescreen=20.0), headless):
        np.testing.assert_array_equal(det.prescreen(query, ref, ref_box, boxes, p, order), order)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_outline_prescreen_must_be_a_finite_weight(bad):
    with pytest.raises(ValueError, match="outline_prescreen must be a finite number >= 0"):
        LiteConfig(outline_prescreen=bad)
