"""The lite detector's verifier: its crops, its embedding, its training, and its place in the fusion."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from dvmcli.detect.heads import AppearanceHead, ProposalHead, TargetHead
from dvmcli.detect.lite import LiteDetector
from dvmcli.detect.refine import VERIFY_SCALE, RefineHead, fuse, fuse_inputs, fusion_uses_similarity
from dvmcli.detect.verify import (
    VERIFY_CONTEXT,
    VERIFY_DIM,
    VERIFY_SIZE,
    VerifyNet,
    verify_crop,
    verify_parts,
    verify_similarity,
    verify_tensor,
)
from dvmcli.errors import WeightsError
from dvmcli.train.detector import train_verifier, verifier_items, verifier_loss
from dvmcli.train.detector.verifier import _augment

S = VERIFY_SIZE


def test_crop_is_a_square_around_the_box_with_the_box_drawn_in():
    img = np.zeros((100, 200, 3), np.uint8)
    img[40:60, 90:130] = (250, 10, 10)  # a 40 x 20 red box
    c = verify_crop(img, (90, 40, 130, 60))
    assert c.shape == (S, S, 4) and c.dtype == np.uint8
    inner = S / VERIFY_CONTEXT  # the box's longer side spans this many crop px
    rows, cols = np.nonzero(c[..., 3])
    assert cols.max() - cols.min() + 1 == pytest.approx(inner, abs=1.5)
    assert rows.max() - rows.min() + 1 == pytest.approx(inner / 2, abs=1.5)
    red = c[..., 0] > 128
    assert red[S // 2, S // 2] and not red[2, 2]  # the box's colour in the middle, context around it
    box = c[..., 3] > 0
    assert (red & box).sum() / (red | box).sum() > 0.9  # here the box is the red object
    edge = verify_crop(img, (0, 0, 20, 20))  # beyond the image: zeros
    assert edge[0, 0, :3].sum() == 0 and edge[S // 2, S // 2, 3] == 255
    whole = verify_crop(img, None)  # the whole image is the box
    assert (whole[..., 3] > 0).sum() == pytest.approx(inner * inner / 2, rel=0.05)


def test_tensor_standardises_colour_and_keeps_the_box():
    c = np.zeros((2, S, S, 4), np.uint8)
    c[0, ..., 3] = 255
    x = verify_tensor(c)
    assert x.shape == (2, 4, S, S) and x.dtype == torch.float32
    assert torch.allclose(x[:, :3], torch.full_like(x[:, :3], -0.45 / 0.25))
    assert torch.equal(x[:, 3], torch.from_numpy(c[..., 3] / 255.0).float())


def test_embeddings_are_unit_and_the_same_in_either_precision():
    torch.manual_seed(0)
    net = VerifyNet().eval()
    x = verify_tensor(np.random.default_rng(0).integers(0, 255, (3, S, S, 4)).astype(np.uint8))
    with torch.no_grad():
        e = net(x)
        e16 = net(x, torch.bfloat16)
    assert e.shape == (3, VERIFY_DIM)
    np.testing.assert_allclose(e.norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert (e * e16).sum(1).min() > 0.99  # bfloat16 convolutions: close to float32


def test_verifier_loss_prefers_the_target_and_has_gradients():
    torch.manual_seed(0)
    ref = torch.nn.functional.normalize(torch.randn(4, 16), dim=1)
    cands = torch.nn.functional.normalize(torch.randn(4, 3, 16), dim=1)
    right = cands.clone()
    right[:, 0] = ref  # each reference's target is itself
    good, parts = verifier_loss(torch.cat([ref, right.flatten(0, 1)]), 4)
    bad, _ = verifier_loss(torch.cat([ref, cands.flatten(0, 1)]), 4)
    assert float(good) < float(bad) and parts["top1"] == 1.0
    net = VerifyNet(dim=16)
    x = torch.randn(4 + 4 * 3, 4, S, S)
    loss, _ = verifier_loss(net(x), 4)
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


def _toy_items(n: int, seed: int = 0) -> dict:
    """Each reference is a square of one of 12 colours; its target the same colour, shifted and
    dimmed; the other candidates other colours. The verifier must learn to compare colours."""
    rng = np.random.default_rng(seed)
    palette = rng.integers(0, 256, (12, 3))
    refs, cands = np.zeros((n, S, S, 4), np.uint8), np.zeros((n, 4, S, S, 4), np.uint8)
    for i in range(n):
        k = rng.permutation(12)[:4]
        refs[i] = verify_crop(_square(palette[k[0]], rng), (20, 20, 44, 44))
        for j in range(4):
            colour = palette[k[j]] * (rng.uniform(0.8, 1.0) if j == 0 else 1.0)
            cands[i, j] = verify_crop(_square(colour, rng), (20, 20, 44, 44))
    return {"refs": torch.from_numpy(refs), "cands": torch.from_numpy(cands), "group": torch.arange(n)}


def _square(colour, rng) -> np.ndarray:
    img = rng.integers(0, 40, (64, 64, 3)).astype(np.uint8)
    dx, dy = rng.integers(-3, 4, 2)
    img[20 + dy : 44 + dy, 20 + dx : 44 + dx] = np.clip(colour, 0, 255)
    return img


def test_verifier_learns_which_candidate_is_the_reference():
    torch.manual_seed(0)
    items = _toy_items(100)
    # lr 3e-3 sometimes collapsed every embedding into one (seeds and CPUs differ); 1e-3 did not.
    net, log = train_verifier(items, steps=150, batch=16, lr=1e-3, val_share=0.2, precision="fp32")
    best = max(v["top1"] for v in log["val"])
    assert best >= 0.8, log["val"]  # chance: 0.25
    assert log["pairs"] == {"train": 80, "val": 20}
    # `--init`: training goes on from the given network (in place), not from a fresh one, which
    # would sit near chance after three steps at this rate.
    before = {k: v.clone() for k, v in net.state_dict().items()}
    again, log2 = train_verifier(items, steps=3, batch=16, lr=1e-5, val_share=0.2, precision="fp32", init=net)
    assert again is net and log2["val"][-1]["top1"] >= 0.8, log2["val"]
    assert any(not torch.equal(before[k], v) for k, v in net.state_dict().items())


def test_augmentation_keeps_the_box_channel_binary(rng):
    crops = torch.from_numpy(_toy_items(3)["cands"].flatten(0, 1).numpy())
    x = _augment(rng, crops)
    assert x.shape == (12, 4, S, S)
    assert set(torch.unique(x[:, 3]).tolist()) <= {0.0, 1.0}
    assert float(x[:, 3].sum()) == float(crops[..., 3].float().sum() / 255)  # turned, not resized


def test_similarity_ranks_the_references_colour_first():
    """A stand-in verifier that embeds the mean standardised colour inside the box."""

    def net(x):
        w = x[:, 3:4]
        return torch.nn.functional.normalize((x[:, :3] * w).sum((2, 3)) / w.sum((2, 3)) + 2.0, dim=1)

    img = np.zeros((80, 160, 3), np.uint8)
    img[10:40, 10:40] = (200, 30, 30)
    img[10:40, 100:130] = (30, 30, 200)
    ref = np.zeros((50, 50, 3), np.uint8)
    ref[10:40, 10:40] = (30, 40, 210)
    boxes = np.array([[10, 10, 40, 40], [100, 10, 130, 40]])
    sim = verify_similarity(net, ref, (10, 10, 40, 40), img, boxes)
    assert sim.shape == (2,) and sim[1] > sim[0] and sim[1] > 0.99
    # Without its box the reference is used whole: mostly black, so the red and blue boxes tie closer.
    loose = verify_similarity(net, ref, None, img, boxes)
    assert loose[1] < sim[1]
    assert verify_similarity(net, ref, None, img, np.zeros((0, 4))).shape == (0,)


def test_fusion_with_the_verifiers_cosine(rng):
    p_rank, p_on, sim = rng.uniform(0.01, 0.99, 20), rng.uniform(0.01, 0.99, 20), rng.uniform(-1, 1, 20)
    X = fuse_inputs(p_rank, p_on, sim)
    assert X.shape == (20, 3)
    np.testing.assert_allclose(X[:, 2], sim * VERIFY_SCALE)
    fusion = {"w": torch.tensor([0.0, 0.0, 1.0]), "b": torch.tensor(-1.0)}
    assert fusion_uses_similarity(fusion) and not fusion_uses_similarity({"w": torch.zeros(2), "b": 0})
    np.testing.assert_allclose(fuse(fusion, p_rank, p_on, sim), 1 / (1 + np.exp(1.0 - sim * VERIFY_SCALE)))
    with pytest.raises(ValueError, match="similarity"):
        fuse(fusion, p_rank, p_on)
    two = {"w": torch.tensor([1.0, 1.0]), "b": torch.tensor(0.0)}
    np.testing.assert_allclose(fuse(two, p_rank, p_on, sim), fuse(two, p_rank, p_on))  # ignored


def _weights(tmp_path, verifier: dict | None, fuse_w) -> str:
    state = {"head." + k: v for k, v in ProposalHead().state_dict().items()}
    state.update({"app." + k: v for k, v in AppearanceHead().state_dict().items()})
    state.update({"tgt." + k: v for k, v in TargetHead(width=16).state_dict().items()})
    state.update({"refine." + k: v for k, v in RefineHead(width=16, hidden=32).state_dict().items()})
    state["fuse.w"], state["fuse.b"] = torch.tensor(fuse_w), torch.tensor(0.0)
    state.update({"verify." + k: v for k, v in (verifier or {}).items()})
    path = tmp_path / "det.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    return str(path)


def test_weights_carry_the_verifier_and_a_broken_one_is_a_weights_error(tmp_path):
    torch.manual_seed(0)
    net = VerifyNet()
    path = _weights(tmp_path, net.state_dict(), [1.0, 1.0, 1.0])
    det = LiteDetector(weights=path)
    assert isinstance(det.verifier, VerifyNet) and fusion_uses_similarity(det.fusion)
    got, want = det.verifier.state_dict(), net.state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert verify_parts({"head.x": torch.zeros(1)}) is None
    broken = dict(net.state_dict())
    broken["fc.weight"] = torch.zeros(VERIFY_DIM, 7)
    with pytest.raises(WeightsError, match="verifier does not load"):
        LiteDetector(weights=_weights(tmp_path, broken, [1.0, 1.0, 1.0]))
    with pytest.raises(WeightsError, match="weighs a verifier"):
        LiteDetector(weights=_weights(tmp_path, None, [1.0, 1.0, 1.0]))


def test_second_stage_reranks_by_the_verifier(tmp_path):
    """A fusion that weighs the verifier alone puts the candidate it prefers first (the last look,
    which would re-rank them by keypoint matches, and the outline pre-screen, which would choose
    other candidates to refine, off)."""
    img = np.random.default_rng(1).integers(0, 60, (96, 128, 3)).astype(np.uint8)
    img[20:50, 10:40] = (220, 40, 40)
    img[50:80, 80:110] = (40, 40, 220)
    ref = np.zeros((64, 64, 3), np.uint8)
    ref[16:48, 16:48] = (40, 40, 220)
    torch.manual_seed(0)
    det = LiteDetector(head=ProposalHead(width=16), appearance=AppearanceHead(), target=TargetHead(width=16),
                       pretrained=False, min_score=0.0, second_stage=3, match_check=0, outline_prescreen=0.0,
                       refiner=RefineHead(width=16, hidden=32).eval(),
                       fusion={"w": torch.tensor([0.0, 0.0, 1.0]), "b": torch.tensor(0.0)},
                       verifier=VerifyNet().eval())  # fmt: skip
    boxes, feats, _ = det.proposals(img, None, ref, (16, 16, 48, 48))
    order = np.argsort(-det.rank(feats), kind="stable")
    top, refined, p_on, sim = det.refine_best(img, ref, (16, 16, 48, 48), boxes, order)
    assert len(top) == len(refined) == len(sim) == min(3, len(boxes))
    d = det(img, reference=ref, reference_box=(16, 16, 48, 48))
    assert list(d.xyxy) == [float(v) for v in refined[int(np.argmax(sim))]]


def test_verifier_items_from_scenes(tmp_path_factory):
    from dvmcli.synth.dataset import SynthConfig, synthesise

    out = tmp_path_factory.mktemp("vscenes")
    synthesise(out, SynthConfig(split="train", objects=6, views=2, pairs_per_object=1, size=128, scenes=4,
                                seed=5, workers=1))  # fmt: skip
    items = verifier_items(out, limit=6, candidates=5)
    n = len(items["group"])
    assert 1 <= n <= 6
    assert items["refs"].shape == (n, S, S, 4) and items["cands"].shape == (n, 5, S, S, 4)
    assert items["refs"].dtype == torch.uint8 and int(items["cands"][:, :, S // 2, S // 2, 3].min()) == 255
    with pytest.raises(ValueError, match="nothing to verify"):
        verifier_items(out, start=10_000)
