"""Metrics against hand-computed values; BOP and multi-view readers on sets built here."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image
from scipy.spatial.transform import Rotation

from dvmcli.cli import cli
from dvmcli.errors import InputError
from dvmcli.eval.datasets import bop_pairs, load_gt, multiview_pairs
from dvmcli.eval.metrics import box_iou, rotation_error_deg, score, summarise, symmetric_rotation_error_deg

from .conftest import EXAMPLES


def rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def test_rotation_error_and_summary():
    assert rotation_error_deg(rz(10), rz(40)) == pytest.approx(30)
    assert rotation_error_deg(np.eye(3), np.eye(3)) == 0
    s = summarise([5, 10, 20, 40])
    assert s == {"n": 4, "mean_deg": 18.75, "median_deg": 15.0, "acc15": 0.5, "acc30": 0.75}
    assert summarise([])["mean_deg"] is None


def test_iou():
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1
    assert box_iou([0, 0, 10, 10], [5, 0, 15, 10]) == pytest.approx(1 / 3)
    assert box_iou([0, 0, 1, 1], [2, 2, 3, 3]) == 0


def test_symmetry_aware_error():
    S = rz(180)  # a 2-fold symmetry about z
    R_r, R_q = np.eye(3), rz(30)
    assert symmetric_rotation_error_deg(R_q @ S, R_r, R_q, [np.eye(3), S]) == pytest.approx(0, abs=1e-6)


def test_score_counts_failures_and_baseline():
    gts = [{"id": "a", "R_delta": rz(20).tolist(), "object": "o"}, {"id": "b", "R_delta": rz(90).tolist()}]
    res = [
        {
            "id": "a",
            "rotation": {"matrix": rz(25).tolist()},
            "translation": {"direction": [0, 0, 1]},
            "bbox": {"source": "given"},
        },
        {"id": "b", "error": "boom"},
    ]
    rep = score(res, gts)
    assert rep["method"]["n"] == 1 and rep["method"]["mean_deg"] == pytest.approx(5)
    assert rep["identity_baseline"]["mean_deg"] == pytest.approx(55)
    # Beside the method, the identity on the same (answered) pairs only.
    assert rep["identity_on_scored"]["n"] == 1 and rep["identity_on_scored"]["mean_deg"] == pytest.approx(20)
    assert rep["failures"] == 1 and rep["per_object"]["o"]["n"] == 1
    sym = [{**gts[0], "symmetries": [np.eye(3).tolist()]}]
    assert score(res, sym, "exclude")["excluded_symmetric"] == 1
    with pytest.raises(ValueError, match="valid: aware"):
        score(res, gts, "maybe")


def _bop_scene(tmp_path):
    """Three images of one object (and a second object twice), BOP layout."""
    scene = tmp_path / "000001"
    (scene / "rgb").mkdir(parents=True)
    gt, cam, info = {}, {}, {}
    K = [500.0, 0, 64, 0, 500.0, 64, 0, 0, 1]
    for i in range(3):
        Image.fromarray(np.full((128, 128, 3), 40 * i, np.uint8)).save(scene / "rgb" / f"{i:06d}.png")
        anns = [
            {"obj_id": 1, "cam_R_m2c": rz(30 * i).reshape(-1).tolist(), "cam_t_m2c": [0, 0, 500 + 10 * i]}
        ]
        infos = [{"bbox_obj": [30, 30, 60, 60], "visib_fract": 0.9}]
        if i < 2:
            anns.append({"obj_id": 2, "cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [0, 0, 400]})
            infos.append({"bbox_obj": [0, 0, 20, 20], "visib_fract": 0.9})
        gt[str(i)], cam[str(i)], info[str(i)] = anns, {"cam_K": K}, infos
    for name, obj in (("scene_gt", gt), ("scene_camera", cam), ("scene_gt_info", info)):
        (scene / f"{name}.json").write_text(json.dumps(obj))
    (tmp_path / "models_info.json").write_text(
        json.dumps({"2": {"symmetries_continuous": [{"axis": [0, 0, 1]}]}})
    )
    return scene


def test_bop_pairs(tmp_path):
    scene = _bop_scene(tmp_path)
    pairs, gts = bop_pairs(scene, n_pairs=6, seed=0)
    assert len(pairs) == 6 and pairs == bop_pairs(scene, n_pairs=6, seed=0)[0]
    g = gts[0]
    a = int(pairs[0]["ref"][-10:-4])
    b = int(pairs[0]["query"][-10:-4])
    np.testing.assert_allclose(g["R_delta"], rz(30 * b) @ rz(30 * a).T, atol=1e-9)
    assert pairs[0]["bbox"] == [30, 30, 90, 90] and pairs[0]["ref_depth"] == 500 + 10 * a
    assert any("symmetries" in g for g in gts) and not all("symmetries" in g for g in gts)
    with pytest.raises(InputError, match="not found"):
        bop_pairs(tmp_path / "nope")


def test_multiview_pairs(tmp_path):
    for i in range(3):
        Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / f"{i}.png")
    K = [[30, 0, 16], [0, 30, 16], [0, 0, 1]]
    lines = [json.dumps({"image": f"{i}.png", "R": rz(10 * i).tolist(), "K": K}) for i in range(3)]
    (tmp_path / "cameras.jsonl").write_text("\n".join(lines))
    pairs, gts = multiview_pairs(tmp_path, n_pairs=4, seed=1)
    assert len(pairs) == 4
    angle = rotation_error_deg(gts[0]["R_delta"], np.eye(3))
    assert angle in (pytest.approx(10), pytest.approx(20))
    with pytest.raises(InputError, match="cameras.jsonl"):
        multiview_pairs(tmp_path / "x")


def test_load_gt_validates(tmp_path):
    (tmp_path / "g.jsonl").write_text('{"id": "a", "R_delta": [[1,0,0],[0,1,0],[0,0,1]]}\n{"id": "b"}\n')
    with pytest.raises(InputError, match=":2:"):
        load_gt(tmp_path / "g.jsonl")


N_EXAMPLES = sum(1 for x in (EXAMPLES / "pairs.jsonl").read_text().splitlines() if x.strip())


def _eval_examples(*extra):
    base = ["eval", "--pairs", str(EXAMPLES / "pairs.jsonl"), "--gt", str(EXAMPLES / "gt.jsonl")]
    return CliRunner().invoke(cli, base + [str(x) for x in extra])


def test_eval_cli_on_examples(tmp_path):
    r = _eval_examples(
        "-o", tmp_path / "r.json", "--plot", tmp_path / "h.png", "--save-results", tmp_path / "res.jsonl"
    )
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "r.json").read_text())
    # duck 25, domino 35, soccerball 30, mug 30 deg apart (examples/make_examples.py)
    assert rep["method"]["n"] == N_EXAMPLES == 4
    assert rep["identity_baseline"]["mean_deg"] == pytest.approx(30, abs=0.1)
    assert (tmp_path / "h.png").stat().st_size > 1000
    # Scoring saved results gives the same numbers without rerunning.
    r2 = _eval_examples("--results", tmp_path / "res.jsonl", "-o", tmp_path / "r2.json")
    assert r2.exit_code == 0
    assert json.loads((tmp_path / "r2.json").read_text())["method"] == rep["method"]


def test_eval_cli_compares_like_for_like_when_pairs_are_missing(tmp_path):
    """Ground truth without a result counts as a failure; the table adds the
    identity on the answered pairs so the comparison is on the same set."""
    rows = (EXAMPLES / "pairs.jsonl").read_text().splitlines()
    pairs = tmp_path / "pairs.jsonl"
    rows0 = json.loads(rows[0])
    for k in ("ref", "query", "K"):
        rows0[k] = str(EXAMPLES / rows0[k])
    pairs.write_text(json.dumps(rows0) + "\n")
    r = CliRunner().invoke(cli, ["eval", "--pairs", str(pairs), "--gt", str(EXAMPLES / "gt.jsonl"),
                                 "-o", str(tmp_path / "r.json")])  # fmt: skip
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["failures"] == N_EXAMPLES - 1 and rep["method"]["n"] == 1
    assert rep["identity_baseline"]["n"] == N_EXAMPLES and rep["identity_on_scored"]["n"] == 1
    assert "identity, same pairs" in r.output and f"{N_EXAMPLES - 1} failed" in r.output


def test_eval_bop_cli(tmp_path):
    scene = _bop_scene(tmp_path)
    r = CliRunner().invoke(
        cli,
        [
            "eval",
            "--bop",
            str(scene),
            "--num-pairs",
            "3",
            "-o",
            str(tmp_path / "r.json"),
            "--symmetric",
            "aware",
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "r.json").read_text())["method"]["n"] == 3
    r = CliRunner().invoke(cli, ["eval", "-o", str(tmp_path / "r.json")])
    assert r.exit_code == 2


def test_errors_by_true_angle():
    gts = [{"id": str(i), "R_delta": rz(a).tolist()} for i, a in enumerate((10, 20, 100))]
    res = [{"id": str(i), "rotation": {"matrix": np.eye(3).tolist()}, "translation": {"direction": [0, 0, 1]},
            "bbox": {"source": "given"}} for i in range(3)]  # fmt: skip
    b = score(res, gts)["by_true_angle"]
    assert b["0-30"]["n"] == 2 and b["0-30"]["mean_deg"] == pytest.approx(15)
    assert b["90-120"]["identity_mean_deg"] == pytest.approx(100)


def test_confidence_report_ranks_errors():
    angles = [5, 10, 40, 80, 120, 160]
    gts = [{"id": str(i), "R_delta": rz(a).tolist()} for i, a in enumerate(angles)]
    res = [
        {
            "id": str(i),
            "rotation": {"matrix": np.eye(3).tolist()},
            "translation": {"direction": [0, 0, 1]},
            "bbox": {"source": "given"},
            "confidence": 1 - a / 180,
        }
        for i, a in enumerate(angles)
    ]
    c = score(res, gts)["confidence"]
    assert c["spearman_conf_vs_error"] == pytest.approx(-1)
    assert c["most_confident_half"]["mean_deg"] < c["least_confident_half"]["mean_deg"]


@pytest.fixture(scope="module")
def synth_views(tmp_path_factory):
    from dvmcli.synth.dataset import SynthConfig, synthesise

    d = tmp_path_factory.mktemp("views")
    cfg = SynthConfig(split="test", objects=2, views=5, size=64, workers=1, seed=2, pairs_per_object=1)
    synthesise(d, cfg)
    return d


class _Oracle:
    """A stand-in estimator that returns the true query rotation (to test the bookkeeping)."""

    class rotation:
        name = "oracle"

    def __init__(self, truth):
        self.truth = truth
        self.calls = []

    def estimate_multi(self, refs, query, **kw):
        from types import SimpleNamespace

        self.calls.append(len(refs))
        return SimpleNamespace(query_rotation=self.truth[query])


def test_reference_trials_are_nested_and_scored(synth_views):
    from dvmcli.eval.references import reference_trials, run_references

    trials = reference_trials(synth_views, n_queries=6, max_refs=3, seed=1)
    assert len(trials) == 6
    for t in trials:
        names = [t["query"]["image"]] + [r["image"] for r in t["refs"]]
        assert len(set(names)) == 4 and len({t["query"]["object"]} | {r["object"] for r in t["refs"]}) == 1
    truth = {}
    for line in (synth_views / "views.jsonl").read_text().splitlines():
        r = json.loads(line)
        truth[str(synth_views / r["image"])] = np.asarray(r["R"])
    oracle = _Oracle(truth)
    rep = run_references(oracle, trials, max_refs=3)
    assert oracle.calls == [1, 2, 3] * 6
    assert [row["k"] for row in rep["by_references"]] == [1, 2, 3]
    for row in rep["by_references"]:
        assert row["method"]["n"] == 6 and row["method"]["mean_deg"] == pytest.approx(0, abs=1e-4)
        assert row["baseline"]["mean_deg"] > 1  # references are other views
    assert rep["failures"] == []


def test_eval_references_cli(tmp_path, synth_views):
    out = tmp_path / "refs.json"
    args = ["eval", "--references", str(synth_views), "--max-refs", "2", "--num-pairs", "2"]
    r = CliRunner().invoke(cli, [*args, "--rotation", "matching", "--no-timings", "-o", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert [row["k"] for row in rep["by_references"]] == [1, 2] and rep["name"] == "matching"
    assert all(row["method"]["n"] + len(rep["failures"]) == 2 for row in rep["by_references"])
    r = CliRunner().invoke(cli, ["eval", "--references", str(tmp_path), "-o", str(out)])
    assert r.exit_code == 2 and "no views.jsonl" in r.stderr
    r = CliRunner().invoke(cli, ["eval", "--references", str(synth_views), "--max-refs", "9", "-o", str(out)])
    assert r.exit_code == 2 and "more than 9 views" in r.stderr


def test_detection_report_gives_recall_by_size_and_occlusion():
    from dvmcli.eval.metrics import ranked_boxes

    I = np.eye(3).tolist()

    def res(pid, top, proposals):
        return {"id": pid, "rotation": {"matrix": I}, "translation": {"direction": [0, 0, 1]},
                "bbox": {"xyxy": top, "source": "detector",
                         "proposals": [{"xyxy": b, "score": 0.1} for b in proposals]}}  # fmt: skip

    far = [300, 300, 310, 310]
    gts = [  # a 40 px object hit at once, a 60 px one found fifth, a 120 px one never found
        {"id": "a", "R_delta": I, "t_query": [0, 0, 1], "bbox": [0, 0, 40, 40], "occlusion": 0.1},
        {"id": "b", "R_delta": I, "t_query": [0, 0, 1], "bbox": [0, 0, 60, 60], "occlusion": 0.5},
        {"id": "c", "R_delta": I, "t_query": [0, 0, 1], "bbox": [0, 0, 120, 120]},
    ]
    results = [
        res("a", [0, 0, 40, 40], [[0, 0, 40, 40], far]),  # the answer repeated among its proposals
        res("b", far, [far, far, far, [0, 0, 60, 60]]),
        res("c", far, [far] * 12),
    ]
    assert ranked_boxes(results[0]["bbox"]) == [[0, 0, 40, 40], far]
    d = score(results, gts)["detection"]
    assert d["n"] == 3 and d["hit_rate@0.5"] == pytest.approx(1 / 3) == d["recall@1"]
    assert d["recall@5"] == pytest.approx(2 / 3) == d["recall@10"]
    assert set(d["by_size_px"]) == {"<48", "48-96", ">96"}
    assert d["by_size_px"]["48-96"]["recall@5"] == 1.0 and d["by_size_px"]["48-96"]["recall@1"] == 0.0
    assert d["by_size_px"][">96"]["recall@10"] == 0.0
    assert set(d["by_occlusion"]) == {"0-0.3", "0.3-0.7"}  # only where the ground truth gives it
    assert d["by_occlusion"]["0-0.3"]["hit_rate@0.5"] == 1.0
    assert d["translation_direction_deg"] == 0.0
    given = [dict(r, bbox={**r["bbox"], "source": "given"}) for r in results]
    assert score(given, gts)["detection"] is None  # given boxes are not the detector's


def test_auroc_against_scipy_and_the_score_report():
    from scipy.stats import mannwhitneyu

    from dvmcli.eval.metrics import _score_report, auroc

    rng = np.random.default_rng(0)
    s, y = rng.uniform(size=50).round(1), rng.uniform(size=50) < 0.4  # rounded: ties
    u = mannwhitneyu(s[y], s[~y]).statistic
    assert auroc(s, y) == pytest.approx(u / (y.sum() * (~y).sum()))
    assert auroc([0.1, 0.9], [False, True]) == 1.0 and auroc([0.9, 0.1], [False, True]) == 0.0
    assert auroc([0.5, 0.5], [True, True]) is None  # one class only
    rep = _score_report([0.05, 0.3, 0.3, 0.8], [False, True, False, True])
    assert rep["auroc_hit"] == pytest.approx(0.875)
    assert rep["by_score"] == {"0-0.1": {"n": 1, "hit_rate": 0.0}, "0.25-0.5": {"n": 2, "hit_rate": 0.5},
                               "0.75-1": {"n": 1, "hit_rate": 1.0}}  # fmt: skip
