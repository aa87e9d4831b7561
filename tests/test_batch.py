"""Batch engines: shards and merging, the Ray engine against the local one, a killed Ray worker."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
from click.testing import CliRunner

from dvmcli.batch import DuplicateId, group_by_reference, parse_shard, reference_order, shard_items, shard_of
from dvmcli.batch.ray_engine import ray_available
from dvmcli.cli import cli
from dvmcli.errors import InputError
from dvmcli.io.results import load_results

from .conftest import EXAMPLES

needs_ray = pytest.mark.skipif(
    not ray_available(), reason="the [ray] extra is not installed (pip install ray[data])"
)


# The engines are under test here, not the rotation: the fast single extractor keeps them quick.
FAST = ("--features", "xfeat")


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def pairs_file(tmp_path, n: int, broken: bool = False, own_references: bool = False):
    """n pairs over the three bundled examples (GT boxes), optionally with a broken line and a
    duplicate; ``own_references``: every pair's reference box a little different (one group each)."""
    names = ("duck", "domino", "soccerball")
    lines = []
    for i in range(n):
        ex = EXAMPLES / names[i % 3]
        g = json.loads((ex / "gt.json").read_text())
        rec = {"id": f"p{i:02d}", "ref": str(ex / "ref.png"), "query": str(ex / "query.png"),
               "K": str(ex / "K.json"), "bbox": g["bbox"], "ref_bbox": g["ref_bbox"]}  # fmt: skip
        if own_references:
            rec["ref_bbox"] = [v + (i // 3) * 0.25 for v in g["ref_bbox"]]
        lines.append(json.dumps(rec))
    if broken:
        lines[1:1] = ["{not json"]
        lines.append(lines[0])  # a duplicate id
    p = tmp_path / "pairs.jsonl"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_shards_partition_the_ids():
    items = [(f"id-{i}", {}) for i in range(200)]
    parts = [shard_items(items, k, 4) for k in range(1, 5)]
    ids = [pid for part in parts for pid, _ in part]
    assert sorted(ids) == sorted(pid for pid, _ in items)
    assert all(len(p) > 20 for p in parts)  # a hash, not a block split
    assert shard_of("id-7", 4) == shard_of("id-7", 4)
    assert parse_shard(" 2/8 ") == (2, 8)
    for bad in ("0/3", "4/3", "1/0", "x", "1-3"):
        with pytest.raises(InputError, match="shard"):
            parse_shard(bad)


def test_shards_then_merge_cover_every_id_once(tmp_path):
    p = pairs_file(tmp_path, 6)
    outs = []
    for k in (1, 2, 3):
        out = tmp_path / f"s{k}.jsonl"
        r = run("batch", "--pairs", p, "-o", out, "--shard", f"{k}/3", "--no-timings", *FAST)
        assert r.exit_code == 0, r.output
        outs.append(out)
    merged = tmp_path / "all.jsonl"
    r = run("merge", *outs, outs[0], "-o", merged, "--pairs", p)  # a shard given twice: duplicates dropped
    assert r.exit_code == 0, r.output
    assert "all 6 ids" in r.stderr
    assert sorted(x["id"] for x in load_results(merged)) == [f"p{i:02d}" for i in range(6)]
    r = run("merge", outs[0], "-o", merged, "--pairs", p)
    assert r.exit_code == 2 and "missing" in r.output
    r = run("batch", "--pairs", p, "-o", merged, "--shard", "4/3")
    assert r.exit_code == 2 and "error: shard" in r.output


def test_address_needs_the_ray_engine(tmp_path):
    r = run("batch", "--pairs", pairs_file(tmp_path, 1), "-o", tmp_path / "o.jsonl", "--address", "x:1")
    assert r.exit_code == 2 and "--address needs --engine ray" in r.output


def test_worker_processes_write_what_one_process_writes(tmp_path):
    p = pairs_file(tmp_path, 6, broken=True)
    one, two = tmp_path / "one.jsonl", tmp_path / "two.jsonl"
    r1 = run("batch", "--pairs", p, "-o", one, "--no-timings", "--workers", "1", *FAST)
    r2 = run("batch", "--pairs", p, "-o", two, "--no-timings", "--workers", "2", "--threads", "1", *FAST)
    assert r1.exit_code == r2.exit_code == 1, r2.output  # the broken and duplicate lines
    assert "2 processes" in r2.stderr
    assert one.read_bytes() == two.read_bytes()
    r = run("batch", "--pairs", p, "-o", two, "--engine", "ray", "--workers", "2")
    assert r.exit_code == 2 and "--workers is for the local engine" in r.output


def test_pairs_that_share_a_reference_are_brought_together_and_grouped():
    def item(i, ref, box=None):
        return f"p{i}", {"ref": ref, "query": f"q{i}.png", "ref_bbox": box, "K_ref": None}

    items = [item(0, "a.png"), item(1, "b.png"), item(2, "a.png", [0, 0, 5, 5]), item(3, "a.png"),
             ("bad", InputError("unreadable")), item(5, "b.png"), item(6, "b.png"),
             item(7, "a.png")]  # fmt: skip
    items.append(("p6", DuplicateId("p6", items[-2][1])))
    order = reference_order(items)
    # each reference's pairs at its first's place; another box is another reference crop;
    # an unreadable line or a duplicate stays where it was among the buckets
    assert [pid for pid, _ in order] == ["p0", "p3", "p7", "p1", "p5", "p6", "p2", "bad", "p6"]
    assert sorted(map(str, order)) == sorted(map(str, items))
    groups = group_by_reference(items, max_group=2)
    assert [[pid for pid, _ in g] for g in groups] == [
        ["p0", "p3"],
        ["p7"],
        ["p1", "p5"],
        ["p6"],
        ["p2"],
        ["bad"],
        ["p6"],
    ]
    assert [it for g in groups for it in g] == order
    assert group_by_reference([]) == [] and reference_order([]) == []
    kept = group_by_reference(items, max_group=2, reorder=False)  # as given: consecutive ones only
    assert [it for g in kept for it in g] == items and [pid for pid, _ in kept[0]] == ["p0"]


def test_full_size_pairs_are_those_whose_objects_both_reach_the_full_crop(tmp_path):
    from PIL import Image

    from dvmcli.batch import full_size_pair
    from dvmcli.sizes import DEFAULT_INPUT_SIZE, working_size

    big = tmp_path / "big.png"
    Image.new("RGB", (640, 200)).save(big)
    # the smallest longer side whose square (x 1.15) still gets the full crop, by the crop rule itself
    edge = next(s for s in range(1, 400) if working_size(s * 1.15, DEFAULT_INPUT_SIZE) == DEFAULT_INPUT_SIZE)
    assert working_size((edge - 1) * 1.15, DEFAULT_INPUT_SIZE) < DEFAULT_INPUT_SIZE

    def spec(q, r=None, ref=big):
        return {"ref": str(ref), "query": "q.png", "bbox": q, "ref_bbox": r}

    assert full_size_pair(spec([0, 0, edge, 10], [5, 5, 5 + edge, 20]))
    assert not full_size_pair(spec([0, 0, edge - 1, 10], [0, 0, 300, 300]))  # the query too small
    assert not full_size_pair(spec([0, 0, 300, 300], [0, 0, 10, edge - 1]))  # the reference too small
    assert full_size_pair(spec([0, 0, 300, 300]))  # no reference box: its whole image (640 px)
    assert not full_size_pair(spec([0, 0, 300, 300], ref=tmp_path / "gone.png"))  # unreadable: weighs nothing
    assert not full_size_pair(spec(None, [0, 0, 300, 300]))  # the detector's box is not known yet
    assert not full_size_pair(InputError("unreadable"))
    assert not full_size_pair(spec([0, 0, 300, 300], [0, 0, 300]))  # a malformed box (the worker reports it)
    assert full_size_pair(spec([0, 0, 100, 100], [0, 0, 100, 100]), crop_scale=2.0)  # the caller's crop scale


def test_groups_of_full_size_pairs_run_first_and_originals_before_duplicates():
    from dvmcli.batch import plan_groups

    def item(i, ref, side):
        return f"p{i}", {"ref": ref, "query": f"q{i}.png", "bbox": [0, 0, side, side],
                         "ref_bbox": [0, 0, 400, 400], "K_ref": None}  # fmt: skip

    items = [item(0, "a.png", 20), item(1, "b.png", 300), item(2, "a.png", 30), ("bad", InputError("x")),
             item(3, "c.png", 300), item(4, "c.png", 300), item(5, "d.png", 40)]  # fmt: skip
    items.append(("p0", DuplicateId("p0", items[0][1])))
    groups = plan_groups(items)
    # c (two full-size pairs), then b (one), then the rest in reference order; the duplicate of
    # p0 after p0, and nothing lost or repeated
    ids = [[pid for pid, _ in g] for g in groups]
    assert ids == [["p3", "p4"], ["p1"], ["p0", "p2"], ["bad"], ["p5"], ["p0"]]
    assert sorted(map(str, (it for g in groups for it in g))) == sorted(map(str, items))
    assert plan_groups([]) == []


def test_benchmark_items_are_ordered_by_reference_within_each_pass(tmp_path):
    from dvmcli.batch import example_items

    rows = [{"id": f"p{i}", "ref": ref, "query": f"q{i}.png"} for i, ref in enumerate("aba")]
    p = tmp_path / "pairs.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    items = example_items(7, p)
    # a pass extracts each reference once; a pair's copy comes a pass later, not next to it
    assert [pid for pid, _ in items] == ["p0-00000", "p2-00001", "p1-00002", "p0-00003", "p2-00004",
                                         "p1-00005", "p0-00006"]  # fmt: skip


def test_default_workers_follow_cores_and_pairs(monkeypatch):
    from dvmcli.batch import pool

    monkeypatch.setattr(pool, "available_cores", lambda: 2)
    assert pool.default_workers(1000) == 2
    assert pool.default_workers(20) == 1  # too few pairs to pay for a second start-up
    assert pool.default_workers(1000, device="cuda") == 1
    monkeypatch.setattr(pool, "available_cores", lambda: 64)
    assert pool.default_workers(10_000) == 4


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@needs_ray
def test_ray_engine_output_equals_the_local_engine(tmp_path, local_ray):
    p = pairs_file(tmp_path, 6, broken=True)
    local, remote = tmp_path / "local.jsonl", tmp_path / "ray.jsonl"
    r1 = run("batch", "--pairs", p, "-o", local, "--no-timings", *FAST)
    r2 = run("batch", "--pairs", p, "-o", remote, "--no-timings", "--engine", "ray", "--actors", "2", *FAST)
    assert r1.exit_code == r2.exit_code == 1  # the broken and duplicate lines
    assert local.read_bytes() == remote.read_bytes()
    ids = [x["id"] for x in load_results(remote)]
    # the pairs of one reference together (all six are full-size pairs, so every group weighs
    # two); the broken line, which weighs nothing, after them, and a duplicate line keeps its
    # error record, after the first
    assert ids == ["p00", "p03", "p01", "p04", "p02", "p05", "line-2", "p00"]


def _worker_pid() -> int | None:
    """A Ray Data actor process (its title names the map worker) of this machine."""
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as fh:
                    if b"MapWorker" in fh.read():
                        return int(d)
            except OSError:
                continue
    return None


@needs_ray
def test_a_killed_ray_worker_loses_and_doubles_nothing(tmp_path, local_ray):
    p = pairs_file(tmp_path, 18, own_references=True)  # 18 groups, so the kill comes mid-run
    out = tmp_path / "ray.jsonl"
    killed, finished = [], threading.Event()

    def killer():
        while not finished.is_set() and not killed:
            if out.exists() and out.read_text().count("\n") >= 2:  # mid-run: some results are in
                pid = _worker_pid()
                if pid:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.05)

    t = threading.Thread(target=killer)
    t.start()
    try:
        r = run("batch", "--pairs", p, "-o", out, "--no-timings", "--engine", "ray", "--actors", "2", *FAST)
    finally:
        finished.set()
        t.join()
    assert killed, "no worker was killed (the run ended first)"
    assert r.exit_code == 0, r.output
    ids = [x["id"] for x in load_results(out)]
    assert sorted(ids) == [f"p{i:02d}" for i in range(18)]  # every id exactly once


def test_worker_processes_report_bad_options_and_keep_an_earlier_output(tmp_path):
    """The workers build the estimator (not the parent): their error is the command's, one line,
    and the output of an earlier run stays as it was until a first result replaces it."""
    p = pairs_file(tmp_path, 4)
    out = tmp_path / "o.jsonl"
    args = ("batch", "--pairs", p, "-o", out, "--no-timings", "--workers", "2", "--threads", "1")
    assert run(*args, *FAST).exit_code == 0
    before = out.read_bytes()
    assert len(before.splitlines()) == 4
    bad = run(*args, "--features", "nope")
    assert bad.exit_code == 2 and "nope" in bad.output and "valid" in bad.output, bad.output
    assert "Traceback" not in bad.output
    assert out.read_bytes() == before
    assert run(*args, *FAST).exit_code == 0
    assert out.read_bytes() == before  # replaced, not appended to
