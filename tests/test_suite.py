"""The validation suite (`dvm eval --suite`): finding sets, scoring, comparing with a baseline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from dvmcli.cli import cli
from dvmcli.errors import InputError
from dvmcli.eval.suite import compare_reports, compare_sets, find_sets, markdown_table, score_set


def rot(deg: float, axis: str = "y") -> list:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix().tolist()


def result(pid: str, R, stage: str, conf: float, ms: float = 10.0) -> dict:
    return {"id": pid, "rotation": {"matrix": R, "stage": stage}, "confidence": conf,
            "timings_ms": {"detect": 0.0, "rotation": ms, "total": ms}}  # fmt: skip


def write_set(folder: Path, angles: list[float]) -> list[dict]:
    folder.mkdir(parents=True)
    rows = [{"id": f"p{i}", "ref": "r.png", "query": "q.png"} for i in range(len(angles))]
    gts = [{"id": f"p{i}", "R_delta": rot(a)} for i, a in enumerate(angles)]
    (folder / "pairs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "gt.jsonl").write_text("".join(json.dumps(g) + "\n" for g in gts))
    return gts


def test_sets_are_found_in_a_folder_of_sets_or_as_one(tmp_path):
    write_set(tmp_path / "all" / "b", [10])
    write_set(tmp_path / "all" / "a", [10])
    (tmp_path / "all" / "notes").mkdir()  # no pairs: not a set
    write_set(tmp_path / "one", [10])
    sets = find_sets([tmp_path / "all", tmp_path / "one"])
    assert [s.name for s in sets] == ["a", "b", "one"]
    with pytest.raises(InputError, match="not found"):
        find_sets([tmp_path / "nowhere"])
    with pytest.raises(InputError, match="no set in"):
        find_sets([tmp_path / "all" / "notes"])
    with pytest.raises(InputError, match="share the name"):
        find_sets([tmp_path / "one", tmp_path / "one"])


def test_a_set_is_scored_with_its_bins_stages_and_calibration():
    gts = [{"id": f"p{i}", "R_delta": rot(a)} for i, a in enumerate([10, 20, 40, 100, 50])]
    res = [
        result("p0", rot(12), "xfeat", 0.9, 100),  # 2 deg off, sure
        result("p1", np.eye(3).tolist(), "identity", 0.0, 20),  # the identity: 20 deg off
        result("p2", rot(40, "x"), "aliked-n16", 0.3, 300),  # wrong axis: a bad answer, unsure
        {"id": "p3", "error": "corrupt image"},
    ]  # p4 has no result
    s = score_set("toy", res, gts)
    assert s["pairs"] == 5 and s["failures"] == 2 and s["method"]["n"] == 3
    assert [p["id"] for p in s["per_pair"]] == ["p0", "p1", "p2"]
    err = [p["error_deg"] for p in s["per_pair"]]
    assert err[0] == pytest.approx(2.0) and err[1] == pytest.approx(20.0) and err[2] > 30
    assert s["identity"]["mean_deg"] == pytest.approx(np.mean([10, 20, 40]))
    assert s["rotation_ms_median"] == 100.0
    assert set(s["by_true_angle"]) == {"0-30", "30-60"} and s["by_true_angle"]["0-30"]["n"] == 2
    assert s["by_true_angle"]["30-60"]["identity_mean_deg"] == pytest.approx(40.0)
    assert s["stages"] == {"aliked-n16": 1, "identity": 1, "xfeat": 1}
    cal = s["calibration"]
    assert cal["auroc_good_vs_bad"] == 1.0  # the sure answer was right, the unsure one wrong
    assert cal["answered"]["n"] == 2 and cal["answered_identity"]["mean_deg"] == pytest.approx(25.0)


def test_older_results_name_their_stage_by_the_fused_source():
    gts = [{"id": "a", "R_delta": rot(30)}]
    old = {"id": "a", "rotation": {"matrix": np.eye(3).tolist()}, "confidence": 0.0,
           "model": {"rotation": "fused", "rotation_source": "identity"}}  # fmt: skip
    assert score_set("x", [old], gts)["per_pair"][0]["stage"] == "identity"


def test_a_comparison_finds_the_flips_and_the_change():
    gts = [{"id": f"p{i}", "R_delta": rot(a)} for i, a in enumerate([10, 20, 30, 40])]
    before = score_set("s", [result("p0", rot(11), "xfeat", 0.8), result("p1", rot(20), "xfeat", 0.7),
                             result("p2", np.eye(3).tolist(), "identity", 0.0),
                             result("p3", rot(40), "xfeat", 0.9)], gts)  # fmt: skip
    eye = np.eye(3).tolist()
    after = score_set("s", [result("p0", eye, "identity", 0.0), result("p1", rot(20), "xfeat", 0.7),
                            result("p2", rot(31), "aliked-n16", 0.5), result("p3", rot(40), "xfeat", 0.9)],
                      gts)  # fmt: skip
    c = compare_sets(after, before)
    assert c["pairs"] == 4 and c["worse"] == 1 and c["better"] == 1
    assert [f["id"] for f in c["to_identity"]] == ["p0"] and [f["id"] for f in c["from_identity"]] == ["p2"]
    flip = c["to_identity"][0]
    assert flip["before"]["stage"] == "xfeat" and flip["after"]["error_deg"] == pytest.approx(10.0)
    assert c["delta_mean_deg"] == pytest.approx(after["method"]["mean_deg"] - before["method"]["mean_deg"])
    assert 0 < c["wilcoxon_p"] <= 1
    same = compare_sets(before, before)
    assert same["wilcoxon_p"] == 1.0 and same["delta_mean_deg"] == 0.0 and not same["to_identity"]
    assert set(compare_reports({"sets": [after]}, {"sets": [before]})) == {"s"}
    with pytest.raises(InputError, match="not a suite report"):
        compare_reports({"sets": [after]}, {"method": {}})


def test_markdown_tables_have_a_row_a_line():
    text = markdown_table(["a", "b"], [["1", "2"], ["3", "4"]])
    assert text.splitlines() == ["| a | b |", "|---|---|", "| 1 | 2 |", "| 3 | 4 |"]


def test_the_suite_command_scores_saved_results_and_compares(tmp_path):
    gts = write_set(tmp_path / "suite" / "toy", [10, 20, 50])
    res = tmp_path / "res"
    res.mkdir()
    rows = [result("p0", rot(11), "xfeat", 0.8), result("p1", np.eye(3).tolist(), "identity", 0.0),
            result("p2", rot(50), "xfeat", 0.9)]  # fmt: skip
    (res / "toy.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    runner = CliRunner()
    first = runner.invoke(cli, ["eval", "--suite", str(tmp_path / "suite"), "--results", str(res),
                                "-o", str(tmp_path / "a.json")])  # fmt: skip
    assert first.exit_code == 0, first.output
    rep = json.loads((tmp_path / "a.json").read_text())
    assert rep["sets"][0]["name"] == "toy" and rep["sets"][0]["method"]["n"] == len(gts)
    rows[1] = result("p1", rot(21), "aliked-n16", 0.5)
    (res / "toy.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    md = tmp_path / "t.md"
    second = runner.invoke(cli, ["eval", "--suite", str(tmp_path / "suite"), "--results", str(res),
                                 "--baseline", str(tmp_path / "a.json"), "-o", str(tmp_path / "b.json"),
                                 "--markdown", str(md)])  # fmt: skip
    assert second.exit_code == 0, second.output
    cmp = json.loads((tmp_path / "b.json").read_text())["comparison"]["toy"]
    assert [f["id"] for f in cmp["from_identity"]] == ["p1"] and cmp["better"] == 1
    assert "| toy |" in md.read_text() and "`p1`" in md.read_text()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--no-boxes"], "--suite runs each set as given"),
        (["--pairs", "x.jsonl"], "exactly one of"),
        (["--baseline", "NOFILE.json"], "cannot read the baseline"),
        (["--results", "NOTADIR"], "folder of SET.jsonl"),
    ],
)
def test_the_suite_command_refuses_bad_input(tmp_path, extra, message):
    write_set(tmp_path / "suite" / "toy", [10])
    (tmp_path / "NOTADIR").write_text("")
    args = ["eval", "--suite", str(tmp_path / "suite"), "-o", str(tmp_path / "o.json"), *extra]
    args = [a.replace("NOFILE", str(tmp_path / "none")) for a in args]
    out = CliRunner().invoke(cli, [a.replace("NOTADIR", str(tmp_path / "NOTADIR")) for a in args])
    assert out.exit_code == 2 and message in out.output


def test_baselines_and_markdown_need_a_suite(tmp_path):
    out = CliRunner().invoke(cli, ["eval", "--pairs", "p.jsonl", "--gt", "g.jsonl", "--markdown", "m.md",
                                   "-o", str(tmp_path / "o.json")])  # fmt: skip
    assert out.exit_code == 2 and "go with --suite" in out.output


def test_the_committed_report_of_the_default_is_a_suite_baseline():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "suite-default.json"
    rep = json.loads(path.read_text())
    names = {s["name"] for s in rep["sets"]}
    assert {"fox", "temple", "co3d-apple", "bottle01", "synth-plain-small", "synth-textured-large"} <= names
    for s in rep["sets"]:
        assert s["method"]["n"] == len(s["per_pair"]) > 0
        assert {"id", "angle_deg", "error_deg", "stage", "confidence"} <= set(s["per_pair"][0])
    same = compare_reports(rep, rep)
    assert all(
        c["delta_mean_deg"] == 0 and not c["to_identity"] and c["wilcoxon_p"] == 1.0 for c in same.values()
    )
