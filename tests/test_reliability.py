"""Faults lose nothing: killed batches resume exactly once, ids cannot escape folders."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
from click.testing import CliRunner
from PIL import Image

from dvmcli.cli import cli
from dvmcli.io.results import load_results

from .conftest import EXAMPLES


def _many_pairs(tmp_path, n):
    """``n`` pairs of the duck example, each with a reference box of its own: one reference group
    and one uncached reference crop a pair, so results reach the file one by one, not in groups
    that a cache hit per pair would finish faster than the test polls."""
    ref = EXAMPLES / "duck" / "ref.png"
    q = EXAMPLES / "duck" / "query.png"
    lines = [json.dumps({"id": f"p{i:03d}", "ref": str(ref), "query": str(q), "bbox": [116, 49, 247, 171],
                         "ref_bbox": [110 + 0.25 * i, 45, 250, 175]})
             for i in range(n)]  # fmt: skip
    p = tmp_path / "pairs.jsonl"
    p.write_text("\n".join(lines) + "\n")
    return p


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", "rb") as fh:
                    stat = fh.read()
            except OSError:
                continue
            if int(stat[stat.rindex(b")") + 2 :].split()[1]) == pid:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            return fh.read().split(b") ")[-1][:1] != b"Z"
    except OSError:
        return False


def test_sigkill_then_resume_gives_every_id_once(tmp_path):
    pairs = _many_pairs(tmp_path, 40)
    out = tmp_path / "out.jsonl"
    # The fast single extractor: the writer and --resume are under test here, not the rotation.
    cmd = [sys.executable, "-m", "dvmcli", "batch", "--pairs", str(pairs), "-o", str(out)]
    cmd += ["--features", "xfeat"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    rng = np.random.default_rng()
    target = int(rng.integers(1, 30))  # kill after a random number of finished lines
    while time.time() < deadline:
        if out.exists() and out.read_bytes().count(b"\n") >= target:
            break
        time.sleep(0.01)
    workers = _children(proc.pid) if os.path.isdir("/proc") else []
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # 40 pairs run in two worker processes here (dvmcli.batch.pool); they end with their parent.
    end = time.time() + 10
    while any(_alive(w) for w in workers) and time.time() < end:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "worker processes outlived their killed parent"
    data = out.read_bytes()
    assert data.count(b"\n") < 40, "the batch finished before it could be killed"
    # Simulate the worst case too: a torn, half-written last line.
    with open(out, "ab") as fh:
        fh.write(b'{"id": "p999", "rotation": {"mat')
    r = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ids = [json.loads(line)["id"] for line in out.read_text().splitlines()]
    assert sorted(ids) == [f"p{i:03d}" for i in range(40)]
    assert len(load_results(out)) == 40


def test_ids_cannot_write_outside_the_overlay_folder(tmp_path):
    ref = str(EXAMPLES / "duck" / "ref.png")
    q = str(EXAMPLES / "duck" / "query.png")
    p = tmp_path / "sub" / "pairs.jsonl"
    p.parent.mkdir()
    p.write_text(json.dumps({"id": "../../evil", "ref": ref, "query": q}) + "\n"
                 + json.dumps({"id": "/etc/passwd", "ref": ref, "query": q}) + "\n")  # fmt: skip
    r = CliRunner().invoke(cli, ["batch", "--pairs", str(p), "-o", str(tmp_path / "o.jsonl"),
                                 "--overlays", str(tmp_path / "ov")])  # fmt: skip
    assert r.exit_code == 0, r.output
    written = sorted(f.name for f in (tmp_path / "ov").iterdir())
    assert written == ["etc_passwd.png", "evil.png"]
    assert not (tmp_path / "evil.png").exists()


def test_extreme_images_give_finite_results(tmp_path):
    Image.fromarray(np.full((10, 3000, 3), 128, np.uint8)).save(tmp_path / "long.png")
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "black.png")
    for a, b in (("long.png", "black.png"), ("black.png", "black.png")):
        r = CliRunner().invoke(cli, ["estimate", str(tmp_path / a), str(tmp_path / b)])
        assert r.exit_code == 0, r.output
        d = json.loads(r.stdout)
        assert d["confidence"] == 0.0 and d["warnings"]
        assert np.all(np.isfinite(d["rotation"]["matrix"]))


def test_same_inputs_give_byte_identical_json(tmp_path):
    args = ["estimate", str(EXAMPLES / "duck" / "ref.png"), str(EXAMPLES / "duck" / "query.png"),
            "--bbox", "116,49,247,171", "--no-timings"]  # fmt: skip
    outs = [CliRunner().invoke(cli, args).stdout for _ in range(2)]
    assert outs[0] == outs[1] and '"total": 0.0' in outs[0]


def test_nan_weights_give_identity_with_warning(tmp_path):
    from dataclasses import replace

    import torch

    from dvmcli.api import Estimator
    from dvmcli.rotation.checkpoint import save_model
    from dvmcli.rotation.network import CONFIGS, DVMNet

    model = DVMNet(replace(CONFIGS["lite"], enc_depth=1, cross_depth=1, dec_depth=1))
    with torch.no_grad():
        model.encoder_embed.weight.fill_(float("nan"))
    save_model(model, tmp_path / "nan.safetensors")
    est = Estimator.from_pretrained(weights=str(tmp_path / "nan.safetensors"), rotation="dvmnet")
    res = est(EXAMPLES / "duck" / "ref.png", EXAMPLES / "duck" / "query.png")
    d = res.to_dict()
    assert d["confidence"] == 0.0 and any("not finite" in w for w in d["warnings"])
    np.testing.assert_array_equal(d["rotation"]["matrix"], np.eye(3))


def test_unexpected_errors_are_one_line_and_do_not_stop_a_batch(tmp_path, monkeypatch):
    from dvmcli.rotation.matching import FeatureMatching

    def boom(self, *a, **k):
        raise RuntimeError("simulated bug\nwith a second line")

    monkeypatch.setattr(FeatureMatching, "estimate", boom)  # the path of both fused and matching
    ref, q = str(EXAMPLES / "duck" / "ref.png"), str(EXAMPLES / "duck" / "query.png")
    r = CliRunner().invoke(cli, ["estimate", ref, q])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and "internal error (RuntimeError)" in r.stderr
    pairs = _many_pairs(tmp_path, 2)
    r = CliRunner().invoke(cli, ["batch", "--pairs", str(pairs), "-o", str(tmp_path / "o.jsonl")])
    assert r.exit_code == 1
    assert [x["error"] for x in load_results(tmp_path / "o.jsonl")] == ["simulated bug", "simulated bug"]
