"""End-to-end CLI runs (CliRunner) on the bundled examples, and every bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from dvmcli.cli import cli
from dvmcli.io import validate_result
from dvmcli.io.results import load_results

from .conftest import EXAMPLES

DUCK = EXAMPLES / "duck"


def run(*args):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r


def one_line_error(r, code=2, contains=None):
    assert r.exit_code == code, r.output
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1, r.stderr
    assert "Traceback" not in r.output + r.stderr
    if contains:
        assert contains in err[0], err[0]


def gt(name):
    return json.loads((EXAMPLES / name / "gt.json").read_text())


def test_estimate_example_prints_contract_json():
    g = gt("duck")
    r = run("estimate", DUCK / "ref.png", DUCK / "query.png", "--K", DUCK / "K.json",
            "--bbox", ",".join(map(str, g["bbox"])), "--prompt", "yellow duck")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    validate_result(d)
    assert d["bbox"]["source"] == "given" and d["model"]["rotation"] == "fused"
    R = np.array(d["rotation"]["matrix"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(d["translation"]["direction"]), 1.0)
    assert d["translation"]["vector"] is None
    # The ray through the box centre is the direction to the true object centre.
    t = np.array(g["t_query"])
    cos = float(np.dot(d["translation"]["direction"], t / np.linalg.norm(t)))
    assert cos > 0.999


def test_estimate_metric_translation_and_query_rotation(tmp_path):
    g = gt("duck")
    (tmp_path / "R.json").write_text(json.dumps({"R": g["ref_rotation"]}))
    out = tmp_path / "r.json"
    r = run("estimate", DUCK / "ref.png", DUCK / "query.png", "--K", DUCK / "K.json",
            "--bbox", ",".join(map(str, g["bbox"])), "--ref-bbox", ",".join(map(str, g["ref_bbox"])),
            "--ref-depth", "4.0", "--ref-rotation", tmp_path / "R.json", "-o", out,
            "--overlay", tmp_path / "o.png")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    d = json.loads(out.read_text())
    validate_result(d)
    assert abs(d["translation"]["depth"] - g["t_query"][2]) < 0.25  # true depth 4.0
    Rq = np.array(d["rotation"]["query_rotation"])
    np.testing.assert_allclose(Rq, np.array(d["rotation"]["matrix"]) @ np.array(g["ref_rotation"]), atol=1e-9)
    img = Image.open(tmp_path / "o.png")
    assert img.size[1] == 480 and img.size[0] > 600


def test_default_K_is_reported():
    r = run("estimate", DUCK / "ref.png", DUCK / "query.png")
    assert r.exit_code == 0
    d = json.loads(r.stdout)
    assert any("no K" in w for w in d["warnings"])
    assert d["K"][0][0] == 320 and d["model"]["detector"] == "lite"
    # The reference is used whole, and no proposal resembles it clearly better than the whole query.
    assert d["bbox"]["source"] == "full-image" and any("the whole query was used" in w for w in d["warnings"])


def _pairs(tmp_path, extra_lines=()):
    lines = [ln for ln in (EXAMPLES / "pairs.jsonl").read_text().splitlines() if ln.strip()]
    for line in lines:
        name = json.loads(line)["id"]
        shutil.copytree(EXAMPLES / name, tmp_path / name)
    p = tmp_path / "pairs.jsonl"
    p.write_text("\n".join([*lines, *extra_lines]) + "\n")
    return p


def test_batch_with_a_broken_line_keeps_the_others(tmp_path):
    p = _pairs(
        tmp_path, ["{not json", json.dumps({"id": "missing", "ref": "nope.png", "query": "duck/query.png"})]
    )
    out = tmp_path / "out.jsonl"
    r = run("batch", "--pairs", p, "-o", out, "--overlays", tmp_path / "ov")
    assert r.exit_code == 1, r.stderr
    res = load_results(out)
    good = ["duck", "domino", "soccerball", "mug"]
    assert [x["id"] for x in res] == [*good, "line-5", "missing"]
    for x in res:
        validate_result(x)
    assert res[4]["error"].startswith("pairs.jsonl:5") and "not found" in res[5]["error"]
    assert sorted(f.name for f in (tmp_path / "ov").iterdir()) == sorted(f"{g}.png" for g in good)
    # Resume: nothing is redone, nothing is duplicated.
    r2 = run("batch", "--pairs", p, "-o", out, "--resume")
    assert r2.exit_code == 0 and "6 skipped" in r2.stderr
    assert len(load_results(out)) == 6


def test_batch_folder_mode_and_duplicate_ids(tmp_path):
    q = tmp_path / "queries"
    q.mkdir()
    for name in ("duck", "domino"):
        shutil.copy(EXAMPLES / name / "query.png", q / f"{name}.png")
    (q / "notes.txt").write_text("ignored")
    out = tmp_path / "o.jsonl"
    r = run("batch", DUCK / "ref.png", q, "-o", out, "--K", DUCK / "K.json")
    assert r.exit_code == 0, r.stderr
    assert [x["id"] for x in load_results(out)] == ["domino", "duck"]
    p = tmp_path / "dup.jsonl"
    line = json.dumps({"id": "x", "ref": str(DUCK / "ref.png"), "query": str(DUCK / "query.png")})
    p.write_text(line + "\n" + line + "\n")
    r = run("batch", "--pairs", p, "-o", out)
    assert r.exit_code == 1
    assert "duplicate id" in load_results(out)[1]["error"]


def test_viz_from_json_and_jsonl(tmp_path):
    out = tmp_path / "r.json"
    run("estimate", DUCK / "ref.png", DUCK / "query.png", "-o", out)
    r = run("viz", out, "-o", tmp_path / "v.png")
    assert r.exit_code == 0 and (tmp_path / "v.png").stat().st_size > 1000
    p = _pairs(tmp_path)
    run("batch", "--pairs", p, "-o", tmp_path / "b.jsonl")
    r = run("viz", tmp_path / "b.jsonl", "-o", tmp_path / "vd")
    n = len(p.read_text().splitlines())
    assert r.exit_code == 0 and len(list((tmp_path / "vd").glob("*.png"))) == n
    one_line_error(run("viz", tmp_path / "b.jsonl", "-o", tmp_path / "x.png"), contains="give a folder")


def test_info():
    r = run("info", "--json")
    d = json.loads(r.stdout)
    assert {"matching", "dvmnet"} <= set(d["rotation_backends"]) and "given" in d["detectors"]
    assert run("info").exit_code == 0
    assert run("--version").stdout.startswith("dvm, version")


@pytest.mark.parametrize(
    "extra,msg",
    [
        (["--K", "nope.json"], "not found"),
        (["--K", "nan,1,2,3"], "NaN"),
        (["--K", "0,300,160,120"], "positive"),
        (["--K", "-300,300,160,120"], "positive"),
        (["--bbox", "1,2,3"], "4 numbers"),
        (["--bbox", "50,50,10,10"], "inverted"),
        (["--bbox", "50,50,50,90"], "empty"),
        (["--bbox", "1000,1000,1100,1100"], "outside"),
        (["--ref-bbox", "-100,-100,-50,-50"], "outside"),
        (["--prompt", "  "], "prompt is empty"),
        (["--rotation", "nope"], "valid names: dvmnet, fused, matching"),
        (["--detector", "nope"], "valid names: foundation, full-image, given, lite"),
        (["--rotation", "dvmnet", "--weights", "missing.safetensors"], "not found"),
        (["--ref-depth", "-1"], "positive"),
        (["--ref-rotation", "nope.json"], "not found"),
        pytest.param(
            ["--device", "cuda"],
            "no CUDA device",
            marks=pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA"),
        ),
    ],
)
def test_bad_inputs_get_one_line_and_exit_2(extra, msg):
    one_line_error(run("estimate", DUCK / "ref.png", DUCK / "query.png", *extra), contains=msg)


def test_bad_files(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    one_line_error(run("estimate", tmp_path / "empty.png", DUCK / "query.png"), contains="empty")
    one_line_error(run("estimate", tmp_path / "none.png", DUCK / "query.png"), contains="not found")
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 64)
    one_line_error(run("estimate", DUCK / "ref.png", DUCK / "query.png", "--rotation", "dvmnet",
                       "--weights", tmp_path / "bad.safetensors"), contains="corrupt")  # fmt: skip
    one_line_error(
        run("batch", "--pairs", tmp_path / "none.jsonl", "-o", tmp_path / "o.jsonl"), contains="not found"
    )
    one_line_error(run("batch", "-o", tmp_path / "o.jsonl"), contains="either --pairs")
    one_line_error(run("estimate"), contains="Missing argument")


def test_several_references(tmp_path):
    g = gt("duck")
    (tmp_path / "R.json").write_text(json.dumps({"R": g["ref_rotation"]}))
    box = ",".join(map(str, g["bbox"]))
    r = run(
        "estimate",
        DUCK / "ref.png",
        DUCK / "query.png",
        "--ref",
        DUCK / "ref.png",
        "--ref-rotation",
        tmp_path / "R.json",
        "--ref-rotation",
        tmp_path / "R.json",
        "--bbox",
        box,
        "--K",
        DUCK / "K.json",
    )
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    validate_result(d)
    assert any("averaged over 2 references" in w for w in d["warnings"])
    Rq, dR = np.array(d["rotation"]["query_rotation"]), np.array(d["rotation"]["matrix"])
    np.testing.assert_allclose(Rq, dR @ np.array(g["ref_rotation"]), atol=1e-9)
    one_line_error(run("estimate", DUCK / "ref.png", DUCK / "query.png", "--ref", DUCK / "ref.png"),
                   contains="as many --ref-rotation")  # fmt: skip


def test_bench_runs():
    r = run("bench", "--runs", "1", "--json")
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["rotation_ms_median"] > 0 and d["total_ms_median"] > 0
    r = run("bench", "--config", "lite", "--runs", "1", "--json")
    assert r.exit_code == 0 and "lite" in json.loads(r.stdout)["what"]
    one_line_error(run("bench", "--config", "nope"), contains="valid names")
    r = run("bench", "--runs", "1", "--json", "--example", "mug", "--features", "xfeat")
    assert r.exit_code == 0 and "the mug example" in json.loads(r.stdout)["what"], r.stderr
    one_line_error(run("bench", "--example", "nope"), contains="bundled examples: domino, duck, mug")
    r = run("bench", "--engine", "detect", "--runs", "1", "--json")
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    assert "lite detector" in d["what"] and d["detect_ms_median"] > 0 and d["known_reference_ms_median"] > 0


def test_bench_batch_engine_times_one_and_several_processes(tmp_path):
    r = run("bench", "--engine", "batch", "--pairs", "4", "--workers", "2", "--features", "xfeat", "--json")
    assert r.exit_code == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [(x["engine"], x["workers"]) for x in rows] == [("local", 1), ("local", 2), ("sift baseline", 2)]
    assert all(x["pairs"] == 4 and x["failed"] == 0 and x["pairs_per_s"] > 0 for x in rows)
    assert rows[0]["ratio_to_first"] == 1.0 and rows[2]["ratio_to_baseline"] == 1.0
    assert rows[1]["ratio_to_baseline"] == pytest.approx(rows[1]["pairs_per_s"] / rows[2]["pairs_per_s"])
    assert {x["pairs_file"] for x in rows} == {"bundled examples"}
    empty = tmp_path / "empty.jsonl"
    empty.write_text("{not json\n")
    one_line_error(run("bench", "--engine", "batch", "--pairs-file", empty), contains="no readable pairs")
