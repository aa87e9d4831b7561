"""Images, intrinsics, pairs files and result JSON: formats and every validator."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dvmcli.errors import InputError
from dvmcli.io import default_K, load_image, parse_K, read_pairs, result_schema, validate_result
from dvmcli.io.pairs import parse_box, parse_rotation
from dvmcli.io.results import append_jsonl, load_results, pretty


def _rgb(h=40, w=60):
    a = np.zeros((h, w, 3), np.uint8)
    a[:, : w // 2] = (200, 10, 10)
    a[:, w // 2 :] = (10, 10, 200)
    return a


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "BMP", "TIFF", "WEBP"])
def test_formats(tmp_path, fmt):
    p = tmp_path / f"x.{fmt.lower()}"
    Image.fromarray(_rgb()).save(p, format=fmt)
    a = load_image(p)
    assert a.shape == (40, 60, 3) and a.dtype == np.uint8
    assert a[5, 5, 0] > 150 and a[5, 55, 2] > 150


def test_modes(tmp_path):
    Image.fromarray(np.full((20, 20), 128, np.uint8)).save(tmp_path / "g.png")
    assert load_image(tmp_path / "g.png")[0, 0].tolist() == [128, 128, 128]
    rgba = np.zeros((20, 20, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[:10, :, 3] = 255  # top opaque red, bottom transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    a = load_image(tmp_path / "a.png")
    assert a[0, 0].tolist() == [255, 0, 0] and a[15, 0].tolist() == [0, 0, 0]
    Image.fromarray(np.full((20, 20), 65535, np.uint16)).save(tmp_path / "d.png")
    assert load_image(tmp_path / "d.png")[0, 0].tolist() == [255, 255, 255]
    Image.fromarray(_rgb()).convert("CMYK").save(tmp_path / "c.jpg")
    c = load_image(tmp_path / "c.jpg")
    assert c[5, 5, 0] > 150 and c[5, 5, 2] < 100
    Image.fromarray(_rgb()).convert("P").save(tmp_path / "p.png")
    assert load_image(tmp_path / "p.png")[5, 5, 0] > 150


def test_exif_orientation(tmp_path):
    img = Image.fromarray(_rgb(40, 60))
    exif = img.getexif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to view
    img.save(tmp_path / "e.jpg", exif=exif)
    a = load_image(tmp_path / "e.jpg")
    assert a.shape == (60, 40, 3)
    assert a[2, 20, 0] > 150  # the red left half is now on top


def test_mislabelled_file_is_read_by_content(tmp_path):
    p = tmp_path / "really_png.jpg"
    Image.fromarray(_rgb()).save(p, format="PNG")
    assert load_image(p).shape == (40, 60, 3)


@pytest.mark.parametrize(
    "make,msg",
    [
        (lambda p: None, "not found"),
        (lambda p: p.write_bytes(b""), "empty"),
        (lambda p: p.write_bytes(b"hello, not an image"), "not a readable image"),
        (lambda p: p.write_bytes(_png_bytes()[:200]), "cannot decode"),
        (lambda p: Image.fromarray(np.zeros((1, 1, 3), np.uint8)).save(p, format="PNG"), "smaller than"),
        (lambda p: p.mkdir(), "folder"),
    ],
    ids=["missing", "empty", "garbage", "truncated", "1x1", "folder"],
)
def test_bad_images(tmp_path, make, msg):
    p = tmp_path / "bad.png"
    make(p)
    with pytest.raises(InputError, match=msg) as e:
        load_image(p)
    assert "\n" not in str(e.value) and "bad.png" in str(e.value)


def _png_bytes() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


K_REF = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])


@pytest.mark.parametrize(
    "content",
    [
        {"fx": 500, "fy": 510, "cx": 320, "cy": 240, "width": 640},
        {"K": K_REF.tolist()},
        K_REF.tolist(),
        {"cam_K": K_REF.reshape(-1).tolist(), "depth_scale": 1.0},
        K_REF.reshape(-1).tolist(),
    ],
    ids=["fx-fy-cx-cy", "K-key", "bare-3x3", "bop-cam_K", "nine-numbers"],
)
def test_K_files(tmp_path, content):
    p = tmp_path / "K.json"
    p.write_text(json.dumps(content))
    np.testing.assert_allclose(parse_K(p), K_REF)
    np.testing.assert_allclose(parse_K(str(p)), K_REF)
    np.testing.assert_allclose(parse_K("K.json", base_dir=tmp_path), K_REF)


def test_K_inline_and_objects():
    np.testing.assert_allclose(parse_K("500,510,320,240"), K_REF)
    np.testing.assert_allclose(parse_K(" 500, 510, 320, 240 "), K_REF)
    np.testing.assert_allclose(parse_K(K_REF.tolist()), K_REF)
    np.testing.assert_allclose(default_K(640, 480), [[640, 0, 320], [0, 640, 240], [0, 0, 1]])


@pytest.mark.parametrize(
    "value,msg",
    [
        ("missing.json", "not found"),
        ("500,510,320", "not found"),
        ("nan,510,320,240", "NaN"),
        ("0,510,320,240", "positive"),
        ("-500,510,320,240", "positive"),
        ([[500, 0, 320], [0, 510, 240]], "three rows"),
        ({"fx": 500}, "needs fx"),
        ([[500, 0, 320], [0, 510, 240], [0, 1, 1]], "last row"),
        (["a", 1, 2, 3], "expected numbers"),
        ("", "empty"),
    ],
)
def test_bad_K(value, msg):
    with pytest.raises(InputError, match=msg):
        parse_K(value)


def test_bad_K_files(tmp_path):
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(InputError, match="cannot parse"):
        parse_K(tmp_path / "bad.json")
    (tmp_path / "nan.json").write_text('{"fx": NaN, "fy": 1, "cx": 1, "cy": 1}')
    with pytest.raises(InputError, match="NaN"):
        parse_K(tmp_path / "nan.json")


@pytest.mark.parametrize(
    "value,msg",
    [("1,2,3", "4 numbers"), ("5,5,5,9", "empty or inverted"), ("9,1,5,8", "inverted"),
     ("a,b,c,d", "numbers"), ([0, 0, float("nan"), 4], "NaN"), (None, "expected")],
)  # fmt: skip
def test_bad_boxes(value, msg):
    with pytest.raises(InputError, match=msg):
        parse_box(value)


def test_boxes():
    assert parse_box("1,2,3,4") == (1, 2, 3, 4)
    assert parse_box([1, 2, 3.5, 4]) == (1, 2, 3.5, 4)


def test_rotation_parsing(tmp_path):
    R = np.eye(3)
    (tmp_path / "R.json").write_text(json.dumps({"R": R.tolist()}))
    np.testing.assert_allclose(parse_rotation(tmp_path / "R.json"), R)
    np.testing.assert_allclose(parse_rotation(R.reshape(-1).tolist()), R)
    with pytest.raises(InputError, match="not a rotation"):
        parse_rotation([[1, 0, 0], [0, 1, 0], [0, 0, -1]])
    with pytest.raises(InputError, match="3x3"):
        parse_rotation([1, 2, 3])
    with pytest.raises(InputError, match="not found"):
        parse_rotation(tmp_path / "none.json")


def test_pairs_file(tmp_path):
    (tmp_path / "K.json").write_text(json.dumps({"fx": 1, "fy": 1, "cx": 0, "cy": 0}))
    lines = [
        json.dumps({"id": "a", "ref": "r.png", "query": "q.png", "K": "K.json", "bbox": [0, 0, 5, 5]}),
        "",
        "{broken",
        json.dumps({"ref": "r.png"}),
        json.dumps({"id": "d", "ref": "r.png", "query": "/abs/q.png", "ref_depth": -1}),
        json.dumps({"ref": "r.png", "query": "q.png", "extra": 1}),
    ]
    (tmp_path / "p.jsonl").write_text("\n".join(lines) + "\n")
    got = list(read_pairs(tmp_path / "p.jsonl"))
    assert [g[0] for g in got] == [1, 3, 4, 5, 6]
    spec = got[0][1]
    assert spec.id == "a" and spec.ref == tmp_path.resolve() / "r.png" and spec.K[0, 0] == 1
    assert isinstance(got[1][1], InputError) and "not valid JSON" in str(got[1][1])
    assert isinstance(got[2][1], InputError) and "'query'" in str(got[2][1])
    assert isinstance(got[3][1], InputError) and got[3][2] == "d" and "ref_depth" in str(got[3][1])
    assert got[4][1].id == "line-6"
    with pytest.raises(InputError, match="not found"):
        list(read_pairs(tmp_path / "nope.jsonl"))


def test_schema_rejects_bad_results():
    assert result_schema()["title"] == "dvm pose result"
    validate_result({"id": "x", "ref": "a", "query": "b", "error": "boom"})
    with pytest.raises(ValueError, match="schema"):
        validate_result({"id": "x", "error": None})
    with pytest.raises(ValueError, match="non-finite"):
        validate_result({"id": "x", "error": "e", "v": float("nan")})


def test_jsonl_round_trip_and_torn_line(tmp_path):
    p = tmp_path / "o.jsonl"
    with open(p, "w") as fh:
        append_jsonl(fh, {"id": "a", "error": "x"})
        append_jsonl(fh, {"id": "b", "error": "y"})
    with open(p, "a") as fh:
        fh.write('{"id": "c", "err')
    assert [r["id"] for r in load_results(p)] == ["a", "b"]
    assert pretty({"m": [[1, 2], [3, 4]]}).count("\n") == 5


def test_result_files(tmp_path):
    (tmp_path / "one.json").write_text(pretty({"id": "a", "error": "x"}))
    assert load_results(tmp_path / "one.json")[0]["id"] == "a"
    with pytest.raises(InputError, match="not found"):
        load_results(tmp_path / "none.json")
    (tmp_path / "e.json").write_text("")
    with pytest.raises(InputError, match="empty"):
        load_results(tmp_path / "e.json")
    Path(tmp_path / "bad.jsonl").write_text('{"id": 1}\nnot json\n{"id": 2}\n')
    with pytest.raises(InputError, match=":2:"):
        load_results(tmp_path / "bad.jsonl")


def test_inline_K_with_decimals_and_odd_paths():
    np.testing.assert_allclose(parse_K("500.5,510.25,320.0,240.75")[0], [500.5, 0, 320.0])
    for bad in ("x" * 5000, "a\x00b.json"):
        with pytest.raises(InputError, match="not found"):
            parse_K(bad)
        with pytest.raises(InputError, match="not found"):
            load_image(bad)


def test_atomic_writes_keep_the_usual_file_mode(tmp_path):
    import os

    from dvmcli.io.results import atomic_write_text

    atomic_write_text(tmp_path / "r.json", "{}")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "r.json").stat().st_mode & 0o777 == 0o666 & ~umask
