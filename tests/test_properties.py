"""Property-based tests (hypothesis) for geometry and the parsers, and a bounded fuzz run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dvmcli import geometry as G
from dvmcli.errors import InputError
from dvmcli.io.intrinsics import parse_K
from dvmcli.io.pairs import parse_box, parse_pair

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
quats = st.lists(finite, min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3)


@given(quats)
def test_quaternion_round_trip(q):
    q = torch.tensor(q, dtype=torch.float64)
    R = G.quaternion_to_matrix(q)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(G.quaternion_to_matrix(G.matrix_to_quaternion(R)), R, atol=1e-9, rtol=0)


@given(quats, quats)
def test_geodesic_is_a_metric(a, b):
    A = G.quaternion_to_matrix(torch.tensor(a, dtype=torch.float64))
    B = G.quaternion_to_matrix(torch.tensor(b, dtype=torch.float64))
    d = float(G.geodesic_angle(A, B))
    assert 0 <= d <= math.pi + 1e-9
    assert d == pytest.approx(float(G.geodesic_angle(B, A)), abs=1e-9)


@settings(suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(st.lists(st.lists(finite, min_size=3, max_size=3), min_size=1, max_size=12),
       st.lists(st.floats(0, 10), min_size=12, max_size=12), quats)  # fmt: skip
def test_procrustes_always_returns_a_rotation(pts, w, q):
    x = torch.tensor(pts, dtype=torch.float64)
    R_true = G.quaternion_to_matrix(torch.tensor(q, dtype=torch.float64))
    R, t = G.weighted_procrustes(x, x @ R_true.T, torch.tensor(w[: len(pts)], dtype=torch.float64))
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6, rtol=0)
    assert float(torch.det(R)) == pytest.approx(1.0, abs=1e-6)


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=20),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5),
    max_leaves=20,
)


@settings(deadline=None)
@given(json_values)
def test_parsers_only_raise_input_errors(value):
    base = Path("/nonexistent-dvm-base")
    for fn in (lambda: parse_K(value, base), lambda: parse_box(value), lambda: parse_pair(value, base, 1)):
        try:
            fn()
        except InputError:
            pass


@given(
    st.dictionaries(st.sampled_from(["id", "ref", "query", "K", "bbox", "prompt", "ref_depth"]), json_values)
)
def test_pair_objects_only_raise_input_errors(obj):
    try:
        parse_pair(obj, Path("/nonexistent-dvm-base"), 1)
    except InputError:
        pass


@given(st.text(max_size=60))
def test_K_strings_only_raise_input_errors(text):
    try:
        K = parse_K(text)
    except InputError:
        return
    assert K.shape == (3, 3) and K[0, 0] > 0


def test_bounded_fuzz_run(tmp_path):
    pytest.importorskip("atheris")
    target = Path(__file__).parent / "fuzz" / "fuzz_parsers.py"
    r = subprocess.run([sys.executable, str(target), "-max_total_time=20", "-rss_limit_mb=4096",
                        f"-artifact_prefix={tmp_path}/"],
                       capture_output=True, text=True, timeout=180)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Done" in r.stderr or "DONE" in r.stderr, r.stderr[-2000:]
    json.dumps(r.returncode)
