"""Photo-like tabletop scenes: the table's geometry, objects resting on it, the camera model, and
the scenes' ground truth (boxes, occlusion, poses that project onto the masks)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from dvmcli.cli import cli
from dvmcli.synth import tabletop as tt
from dvmcli.synth.dataset import MAX_OCCLUSION, TABLETOP_SIZE, SynthConfig, synthesise
from dvmcli.train.detector.common import PAD_GREY, _letterbox


def _camera(seed=0, object_px=60.0):
    return tt.table_camera(np.random.default_rng(seed), 640, 480, object_px)


@pytest.mark.parametrize("seed", range(5))
def test_camera_looks_down_at_the_table(seed):
    cam = _camera(seed)
    np.testing.assert_allclose(cam.R_wc @ cam.R_wc.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(cam.R_wc) == pytest.approx(1.0)
    C = cam.centre
    assert C[2] > 0  # above the table
    # The optical axis points down, 25-70 deg below the horizon (a few degrees of roll aside).
    fwd = cam.R_wc[2]
    assert 20 < np.degrees(np.arcsin(-fwd[2])) < 75
    # A radius-1 object at the table's origin is about object_px wide.
    depth = (cam.R_wc @ np.zeros(3) + cam.t_wc)[2]
    assert 2 * cam.K[0, 0] / depth == pytest.approx(60.0, rel=0.15)


def test_table_hits_lie_on_the_table_and_project_back():
    cam = _camera(1)
    hits = cam.table_hits()
    ok = np.isfinite(hits[..., 0])
    assert ok[-1].all()  # the bottom row looks at the table
    pts = hits[ok][::97]
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-9)
    v, u = np.nonzero(ok)
    uv = cam.project(pts)
    np.testing.assert_allclose(uv, np.stack([u, v], 1)[::97] + 0.5, atol=1e-6)


def test_rest_on_table_touches_the_plane():
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(200, 3))
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    p = tt.rest_on_table(verts, R, 0.8, (0.3, -0.2))
    z = (verts @ R.T * 0.8 + p)[:, 2]
    assert z.min() == pytest.approx(0.0, abs=1e-12) and p[0] == 0.3 and p[1] == -0.2


def test_shadow_falls_on_the_far_side_from_the_light():
    cam = _camera(2, object_px=80)
    box = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.3, 0.3) for z in (0.0, 1.5)])
    light = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)  # from +x, 45 deg up
    mask = tt.cast_shadow_mask(cam, box, light)
    assert mask.sum() > 50
    # The shadow's far end on the table is at x = -0.3 - 1.5 (pushed away from the light).
    far = cam.project(np.array([[-1.7, 0.0, 0.0]]))[0]
    r, c = int(far[1]), int(far[0])
    if 0 <= r < 480 and 0 <= c < 640:
        assert mask[max(r - 3, 0) : r + 4, max(c - 3, 0) : c + 4].max() > 0


def test_camera_model_keeps_shape_and_follows_its_seed():
    img = np.random.default_rng(0).uniform(0, 1, (48, 64, 3)).astype(np.float32)
    a = tt.apply_camera_model(np.random.default_rng(3), img)
    b = tt.apply_camera_model(np.random.default_rng(3), img)
    c = tt.apply_camera_model(np.random.default_rng(4), img)
    assert a.shape == (48, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_table_textures_of_every_kind():
    from dvmcli.synth.dataset import photo_sources

    kinds = set()
    for s in range(40):
        tex, kind = tt.table_texture(np.random.default_rng(s), photo_sources(), 64)
        assert tex.shape == (64, 64, 3) and 0 <= tex.min() and tex.max() <= 1 and tex.std() > 0
        kinds.add(kind)
    assert {"wood", "cloth", "paper"} <= kinds


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    out = tmp_path_factory.mktemp("tabletop")
    cfg = SynthConfig(split="test", objects=6, views=2, pairs_per_object=1, size=64, scenes=3, workers=1,
                      seed=3, scene_style="tabletop")  # fmt: skip
    synthesise(out, cfg)
    return out


def test_tabletop_scenes_ground_truth(tabletop):
    scenes = [json.loads(x) for x in (tabletop / "scenes.jsonl").read_text().splitlines()]
    assert len(scenes) == 3
    for sc in scenes:
        assert sc["style"] == "tabletop" and 5 <= sc["objects"] <= 15
        img = np.asarray(Image.open(tabletop / sc["image"]))
        labels = np.asarray(Image.open(tabletop / sc["masks"]))
        assert img.shape == (TABLETOP_SIZE[1], TABLETOP_SIZE[0], 3) and labels.shape == img.shape[:2]
        K = np.asarray(sc["K"])
        for t in sc["targets"]:
            ys, xs = np.nonzero(labels == t["mask_value"])
            assert [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] == t["bbox"]
            assert 0 <= t["occlusion"] <= 1 and t["pixels"] == len(xs)
            R, tr = np.asarray(t["R"]), np.asarray(t["t"])
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            # The object's origin is in front of the camera, and where it projects is near its box
            # (inside it, give or take the object's size, when it is not hidden).
            uv = K @ tr
            assert uv[2] > 0
            u, v = uv[:2] / uv[2]
            w = max(t["bbox"][2] - t["bbox"][0], t["bbox"][3] - t["bbox"][1])
            if t["occlusion"] < 0.3:
                assert t["bbox"][0] - w <= u <= t["bbox"][2] + w and t["bbox"][1] - w <= v <= t["bbox"][3] + w
    # Detector pairs: no target hidden beyond MAX_OCCLUSION, its occlusion in the ground truth.
    gts = [json.loads(x) for x in (tabletop / "scene_gt.jsonl").read_text().splitlines()]
    assert gts and all(g["occlusion"] <= MAX_OCCLUSION for g in gts)


def test_tabletop_is_deterministic(tabletop, tmp_path):
    cfg = SynthConfig(split="test", objects=6, views=2, pairs_per_object=1, size=64, scenes=1, workers=1,
                      seed=3, scene_style="tabletop")  # fmt: skip
    synthesise(tmp_path, cfg)
    a = np.asarray(Image.open(tmp_path / "scenes" / "0000.png"))
    b = np.asarray(Image.open(tabletop / "scenes" / "0000.png"))
    assert np.array_equal(a, b)


def test_bad_scene_style_is_refused():
    with pytest.raises(ValueError, match="valid: studio, tabletop"):
        SynthConfig(scene_style="kitchen")
    r = CliRunner().invoke(cli, ["synth", "/tmp/never", "--scene-style", "kitchen"])
    assert r.exit_code == 2 and "kitchen" in r.output


def test_letterbox_keeps_aspect_and_square_images_as_they_were():
    import cv2

    sq = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    out, s = _letterbox(sq, 32)
    assert s == 0.5 and np.array_equal(out, cv2.resize(sq, (32, 32), interpolation=cv2.INTER_LINEAR))
    wide = np.full((48, 64), 7, np.uint8)
    out, s = _letterbox(wide, 32, nearest=True)
    assert out.shape == (32, 32) and s == 0.5
    assert (out[:24] == 7).all() and (out[24:] == 0).all()
    img, _ = _letterbox(np.zeros((48, 64, 3), np.uint8), 32)
    assert (img[24:] == PAD_GREY).all() and (img[:24] == 0).all()
