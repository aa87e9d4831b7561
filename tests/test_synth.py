"""The renderer's ground truth and the data engine's promises (split, determinism)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from dvmcli.cli import cli
from dvmcli.synth.assets import named_meshes, object_split, procedural_meshes
from dvmcli.synth.dataset import SynthConfig, colour_name, select_objects, synthesise
from dvmcli.synth.render import Renderer


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


@pytest.mark.parametrize("name", ["duck", "proc-001"])
def test_projected_mesh_matches_rendered_mask(tmp_path, renderer, name):
    """Vertices projected with our (R, t, K) land on the rendered silhouette."""
    from scipy.spatial.transform import Rotation

    asset = (named_meshes(["duck"], tmp_path) if name == "duck" else procedural_meshes([1], tmp_path))[0]
    K = np.array([[150.0, 0, 70], [0, 160, 58], [0, 0, 1]])
    R = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.3, -0.2, 5.0])
    rgb, labels = renderer.render(
        [{"mesh": asset.obj_path, "R": R, "t": t, "texture": asset.texture}], K, 128, 120
    )
    mask = labels == 0
    assert rgb.shape == (120, 128, 3) and mask.sum() > 200
    X = asset.vertices @ R.T + t
    uv = X @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    ys, xs = np.nonzero(mask)
    # Silhouette box vs projected box: within 1.5 px on every side.
    np.testing.assert_allclose(
        [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()],
        [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1],
        atol=1.5,
    )
    # Every vertex lies within 1.5 px of a silhouette pixel.
    import cv2

    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
    ij = np.clip(np.floor(uv).astype(int), 0, [127, 119])
    assert dist[ij[:, 1], ij[:, 0]].max() <= 1.5


def test_split_is_disjoint_and_fixed():
    tr, trn = object_split("train")
    te, ten = object_split("test")
    assert not set(tr) & set(te) and not set(trn) & set(ten)
    assert len(tr) == 800 and len(te) == 200 and "duck" in ten
    with pytest.raises(ValueError, match="valid names: test, train"):
        object_split("val")


def test_synthesise_is_deterministic_and_complete(tmp_path):
    cfg = SynthConfig(
        split="test", objects=3, views=3, pairs_per_object=2, size=64, scenes=1, workers=1, seed=5
    )
    a = synthesise(tmp_path / "a", cfg)
    b = synthesise(tmp_path / "b", cfg)
    assert a["views"] == b["views"] >= 6 and a["pairs"] == 6 and a["scenes"] == 1
    for f in ("views.jsonl", "pairs.jsonl", "gt.jsonl", "scenes.jsonl"):
        assert (tmp_path / "a" / f).read_text() == (tmp_path / "b" / f).read_text(), f
    row = json.loads((tmp_path / "a" / "views.jsonl").read_text().splitlines()[0])
    img_a = np.asarray(Image.open(tmp_path / "a" / row["image"]))
    img_b = np.asarray(Image.open(tmp_path / "b" / row["image"]))
    assert np.array_equal(img_a, img_b)
    pair = json.loads((tmp_path / "a" / "pairs.jsonl").read_text().splitlines()[0])
    gt = json.loads((tmp_path / "a" / "gt.jsonl").read_text().splitlines()[0])
    assert pair["id"] == gt["id"] and {"ref", "query", "K", "bbox", "prompt"} <= set(pair)
    R = np.asarray(gt["R_delta"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    scene = json.loads((tmp_path / "a" / "scenes.jsonl").read_text())
    assert scene["targets"] and all(t["prompt"] for t in scene["targets"])
    labels = np.asarray(Image.open(tmp_path / "a" / scene["masks"]))
    for t in scene["targets"]:
        ys, xs = np.nonzero(labels == t["mask_value"])
        assert [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] == t["bbox"]


def test_two_workers_give_the_same_data(tmp_path):
    base = dict(split="train", objects=2, views=2, pairs_per_object=1, size=48, seed=2)
    synthesise(tmp_path / "one", SynthConfig(**base, workers=1))
    synthesise(tmp_path / "two", SynthConfig(**base, workers=2))
    assert (tmp_path / "one" / "views.jsonl").read_text() == (tmp_path / "two" / "views.jsonl").read_text()


def test_synth_cli(tmp_path):
    r = CliRunner().invoke(
        cli,
        [
            "synth",
            str(tmp_path / "s"),
            "--split",
            "test",
            "--objects",
            "2",
            "--views",
            "2",
            "--size",
            "48",
            "--workers",
            "1",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "images/s" in r.stderr and (tmp_path / "s" / "meta.json").exists()


def test_colour_names():
    assert colour_name((0.9, 0.1, 0.1)) == "red" and colour_name((0.1, 0.2, 0.9)) == "blue"


def test_box_uvs_cover_the_texture_without_collapsing():
    from dvmcli.synth.assets import box_uvs

    # An octahedron: every face is equally tilted, two vertices sit at the poles.
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    uv, ft = box_uvs(V, F, fn)
    assert uv.shape == (24, 2) and ft.shape == (8, 3) and np.all((uv >= 0) & (uv <= 1))
    tri = uv[ft]  # (8, 3, 2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert np.all(area > 0.05)  # no face squeezed to a sliver (a spherical map collapses at the poles)


def test_textures_include_photos_and_full_contrast(tmp_path):
    from PIL import Image

    from dvmcli.synth.dataset import make_textures, photo_sources

    photos = photo_sources()
    assert all(p.is_file() for p in photos)
    paths = make_textures(tmp_path, 10, seed=0, size=64)
    assert len(paths) == 10 and all(p.is_file() for p in paths)
    for p in paths:
        a = np.asarray(Image.open(p).convert("L"), np.float32)
        assert a.max() - a.min() > 60, p  # high contrast, something to match
    if photos:  # kinds 5-9 are photo crops: many distinct grey levels
        assert len(np.unique(np.asarray(Image.open(paths[7]).convert("L")))) > 60  # cells have <= 40


def test_train_split_has_named_and_composed_objects_the_test_split_lacks(tmp_path):
    from dvmcli.synth.assets import COMPOSED_TRAIN, NAMED, TRAIN_NAMED, composed_meshes, composed_obj

    assert not set(TRAIN_NAMED) & set(NAMED) and COMPOSED_TRAIN > 0
    a = composed_obj(7, tmp_path / "a.obj").read_text()
    assert composed_obj(7, tmp_path / "b.obj").read_text() == a  # deterministic in the index
    assert composed_obj(8, tmp_path / "c.obj").read_text() != a
    (m,) = composed_meshes([7], tmp_path)
    assert m.name == "comp-0007" and np.linalg.norm(m.vertices, axis=1).max() == pytest.approx(1.0, abs=1e-4)
    cfg = SynthConfig(split="train", objects=120, views=2, pairs_per_object=1, size=32, workers=1, seed=0)
    names = [o.name for o in select_objects(cfg, tmp_path)]
    assert len(set(names)) == 120
    assert any(n.startswith("comp-") for n in names) and any(n.startswith("proc-") for n in names)
    assert any(n in TRAIN_NAMED for n in names) and not any(n in NAMED for n in names)


def test_pairs_keep_within_the_angle_limit():
    from scipy.spatial.transform import Rotation

    from dvmcli.eval.metrics import rotation_error_deg
    from dvmcli.synth.dataset import make_pairs

    # one object, views about the y axis at 0, 40, 80, ..., 320 deg
    views = [{"object": "o", "image": f"{v}.png", "mask": f"{v}_m.png", "K": np.eye(3).tolist(),
              "bbox": [0, 0, 1, 1], "t": [0, 0, 2], "prompt": "o",
              "R": Rotation.from_euler("y", 40 * v, degrees=True).as_matrix().tolist()}
             for v in range(9)]  # fmt: skip
    pairs, gts = make_pairs(views, SynthConfig(pairs_per_object=50, max_angle_deg=85))
    angles = [rotation_error_deg(g["R_delta"], np.eye(3)) for g in gts]
    # 9 views, each with two neighbours at 40 and two at 80 deg: 36 ordered pairs within 85
    assert len(pairs) == 36 and max(angles) <= 85 and len({(p["ref"], p["query"]) for p in pairs}) == 36
    few = make_pairs(views, SynthConfig(pairs_per_object=5, max_angle_deg=45))[1]
    assert len(few) == 5 and all(abs(rotation_error_deg(g["R_delta"], np.eye(3)) - 40) < 1e-6 for g in few)
    assert len(make_pairs(views, SynthConfig(pairs_per_object=7))[0]) == 7  # no limit: as many as asked
    with pytest.raises(ValueError, match="max_angle_deg"):
        SynthConfig(max_angle_deg=0)
    r = CliRunner().invoke(cli, ["synth", "x", "--max-angle", "200"])
    assert r.exit_code == 2 and "--max-angle" in r.output
