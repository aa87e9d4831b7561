"""Closed-form geometry against scipy and roma, in float32 and float64, plus gradchecks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch
from scipy.spatial.transform import Rotation

from dvmcli import geometry as G

DTYPES = [torch.float32, torch.float64]


def tol(dtype):
    return {"atol": 1e-5, "rtol": 1e-4} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-9}


def random_R(n, dtype, seed=0):
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix()).to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_6d_columns_matches_roma_gramschmidt(dtype):
    x = torch.randn(50, 3, 2, dtype=dtype, generator=torch.Generator().manual_seed(1))
    ours = G.rotation_6d_to_matrix(x.transpose(-1, -2).reshape(50, 6), "columns")
    torch.testing.assert_close(ours, roma.special_gramschmidt(x), **tol(dtype))


@pytest.mark.parametrize("dtype", DTYPES)
def test_6d_rows_is_transpose_of_columns(dtype):
    d6 = torch.randn(20, 6, dtype=dtype)
    torch.testing.assert_close(
        G.rotation_6d_to_matrix(d6, "rows"), G.rotation_6d_to_matrix(d6, "columns").transpose(-1, -2)
    )


@pytest.mark.parametrize("conv", ["rows", "columns"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_6d_round_trip(conv, dtype):
    R = random_R(30, dtype)
    torch.testing.assert_close(
        G.rotation_6d_to_matrix(G.matrix_to_rotation_6d(R, conv), conv), R, **tol(dtype)
    )


def test_6d_bad_convention_and_shape():
    with pytest.raises(ValueError, match="valid: 'rows', 'columns'"):
        G.rotation_6d_to_matrix(torch.zeros(6), "diagonal")
    with pytest.raises(ValueError, match="valid"):
        G.matrix_to_rotation_6d(torch.eye(3), "x")
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        G.rotation_6d_to_matrix(torch.zeros(5))


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_against_scipy(dtype):
    rot = Rotation.random(100, random_state=3)
    R = torch.from_numpy(rot.as_matrix()).to(dtype)
    q = torch.from_numpy(rot.as_quat()).to(dtype)  # xyzw
    torch.testing.assert_close(G.quaternion_to_matrix(q), R, **tol(dtype))
    ours = G.matrix_to_quaternion(R)
    ref = torch.where(q[:, 3:] < 0, -q, q)
    torch.testing.assert_close(ours, ref, **tol(dtype))
    q_roma = roma.rotmat_to_unitquat(R)
    torch.testing.assert_close(ours, q_roma * torch.sign(q_roma[:, 3:]),
                               **tol(dtype))  # fmt: skip


def test_quaternion_near_180_degrees():
    for axis in np.eye(3):
        R = torch.from_numpy(Rotation.from_rotvec(axis * (math.pi - 1e-7)).as_matrix())
        q = G.matrix_to_quaternion(R)
        torch.testing.assert_close(G.quaternion_to_matrix(q), R, atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_angle_against_scipy(dtype):
    rot = Rotation.random(100, random_state=4)
    v = torch.from_numpy(rot.as_rotvec()).to(dtype)
    torch.testing.assert_close(
        G.axis_angle_to_matrix(v), torch.from_numpy(rot.as_matrix()).to(dtype), **tol(dtype)
    )
    torch.testing.assert_close(
        G.matrix_to_axis_angle(torch.from_numpy(rot.as_matrix()).to(dtype)), v, **tol(dtype)
    )


def test_axis_angle_zero_is_finite_with_gradient():
    v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R = G.axis_angle_to_matrix(v)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64))
    R.sum().backward()
    assert torch.all(torch.isfinite(v.grad))


@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_against_roma(dtype):
    A, B = random_R(64, dtype, 5), random_R(64, dtype, 6)
    torch.testing.assert_close(
        G.geodesic_angle(A, B),
        roma.rotmat_geodesic_distance(A, B),
        atol=2e-4 if dtype == torch.float32 else 1e-9,
        rtol=0,
    )  # noqa: E501
    assert torch.allclose(
        G.geodesic_angle(A, A), torch.zeros(64, dtype=dtype), atol=1e-3 if dtype == torch.float32 else 1e-7
    )
    assert torch.allclose(G.geodesic_angle_deg(A, B), G.geodesic_angle(A, B).rad2deg())


def test_geodesic_small_angles_are_accurate():
    for theta in (1e-6, 1e-4, 1e-2):
        R = torch.from_numpy(Rotation.from_rotvec([0, 0, theta]).as_matrix())
        assert float(G.geodesic_angle(R, torch.eye(3, dtype=torch.float64))) == pytest.approx(theta, rel=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_procrustes_against_scipy_align_vectors(dtype):
    rng = np.random.default_rng(7)
    a = rng.normal(size=(40, 3))
    w = rng.uniform(0.1, 2, 40)
    R_true = Rotation.random(random_state=8)
    b = R_true.apply(a) + rng.normal(scale=0.05, size=a.shape)
    ref, _ = Rotation.align_vectors(b, a, weights=w)  # rotation mapping a onto b, no centring
    R, t = G.weighted_procrustes(torch.from_numpy(a).to(dtype), torch.from_numpy(b).to(dtype),
                                 torch.from_numpy(w).to(dtype), center="none")  # fmt: skip
    torch.testing.assert_close(
        R, torch.from_numpy(ref.as_matrix()).to(dtype), atol=1e-5 if dtype == torch.float32 else 1e-9, rtol=0
    )  # noqa: E501
    assert torch.all(t == 0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_weighted_procrustes_against_roma_registration(dtype):
    g = torch.Generator().manual_seed(9)
    x = torch.randn(8, 30, 3, dtype=dtype, generator=g)
    y = torch.randn(8, 30, 3, dtype=dtype, generator=g) + x @ random_R(1, dtype)[0].T
    w = torch.rand(8, 30, dtype=dtype, generator=g)
    R_ref, t_ref = roma.rigid_points_registration(x, y, weights=w)
    R, t = G.weighted_procrustes(x, y, w)
    torch.testing.assert_close(R, R_ref, **tol(dtype))
    torch.testing.assert_close(t, t_ref, **tol(dtype))


def test_procrustes_recovers_exact_pose_and_fixes_reflection():
    x = torch.randn(50, 3, dtype=torch.float64)
    R_true = random_R(1, torch.float64, 11)[0]
    y = x @ R_true.T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    R, t = G.weighted_procrustes(x, y)
    torch.testing.assert_close(R, R_true)
    torch.testing.assert_close(t, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    # A mirrored target: the best *rotation* must still have det +1.
    R2, _ = G.weighted_procrustes(x, x * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert float(torch.det(R2)) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "case",
    ["zero_weights", "coincident", "collinear", "single_point"],
)
@pytest.mark.parametrize("dtype", DTYPES)
def test_procrustes_degenerate_stays_finite(case, dtype):
    x = torch.randn(20, 3, dtype=dtype)
    w = torch.ones(20, dtype=dtype)
    y = x.clone()
    if case == "zero_weights":
        w = torch.zeros(20, dtype=dtype)
    elif case == "coincident":
        x = torch.zeros(20, 3, dtype=dtype)
        y = torch.zeros(20, 3, dtype=dtype)
    elif case == "collinear":
        x = torch.linspace(-1, 1, 20, dtype=dtype)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=dtype)
        y = x.clone()
    else:
        x, y, w = x[:1], y[:1], w[:1]
    R, t = G.weighted_procrustes(x, y, w)
    assert torch.all(torch.isfinite(R)) and torch.all(torch.isfinite(t))
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=dtype), atol=1e-5, rtol=0)
    assert float(torch.det(R)) == pytest.approx(1.0, abs=1e-5)
    if case in ("zero_weights", "coincident"):
        torch.testing.assert_close(R, torch.eye(3, dtype=dtype), atol=1e-6, rtol=0)


def test_procrustes_bad_center():
    with pytest.raises(ValueError, match="valid: 'weighted', 'unweighted', 'none'"):
        G.weighted_procrustes(torch.zeros(4, 3), torch.zeros(4, 3), center="median")
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        G.weighted_procrustes(torch.zeros(4, 3), torch.zeros(5, 3))


def test_gradcheck_procrustes_and_conversions():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(12, 3, dtype=torch.float64, generator=g)
    y = x @ random_R(1, torch.float64, 3)[0].T + 0.1 * torch.randn(12, 3, dtype=torch.float64, generator=g)
    w = torch.rand(12, dtype=torch.float64, generator=g).requires_grad_()
    y.requires_grad_()
    assert torch.autograd.gradcheck(lambda y, w: G.weighted_procrustes(x, y, w)[0], (y, w))
    d6 = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: G.rotation_6d_to_matrix(d, "columns"), (d6,))
    q = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(G.quaternion_to_matrix, (q,))
    v = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(G.axis_angle_to_matrix, (v,))
    R = random_R(4, torch.float64, 1).requires_grad_()
    Q = random_R(4, torch.float64, 2)
    assert torch.autograd.gradcheck(lambda R: G.geodesic_angle(R, Q), (R,))


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_averaging(dtype):
    base = random_R(1, dtype, 12)[0]
    noise = torch.from_numpy(
        Rotation.from_rotvec(np.random.default_rng(1).normal(scale=0.05, size=(7, 3))).as_matrix()
    ).to(dtype)  # noqa: E501
    Rs = noise @ base
    for f in (G.average_rotations_6d, G.average_rotations_chordal):
        m = f(Rs)
        assert float(G.geodesic_angle(m, base).max()) < 0.05
        torch.testing.assert_close(m @ m.transpose(-1, -2), torch.eye(3, dtype=dtype), **tol(dtype))
    # Identical inputs average to themselves; weights select.
    torch.testing.assert_close(G.average_rotations_chordal(base.expand(3, 3, 3)), base, **tol(dtype))
    w = torch.tensor([0, 1, 0, 0, 0, 0, 0], dtype=dtype)
    torch.testing.assert_close(G.average_rotations_6d(Rs, w), Rs[1], **tol(dtype))
    torch.testing.assert_close(G.average_rotations_chordal(Rs, w), Rs[1], **tol(dtype))
    # Chordal mean equals roma's special procrustes of the mean matrix.
    torch.testing.assert_close(
        G.average_rotations_chordal(Rs), roma.special_procrustes(Rs.mean(0)), **tol(dtype)
    )


def test_backproject_project_round_trip():
    K = torch.tensor([[500.0, 0, 320], [0, 480.0, 240], [0, 0, 1]], dtype=torch.float64)
    uv = torch.tensor([[320.0, 240.0], [10.0, 470.0]], dtype=torch.float64)
    X = G.backproject(uv, K, torch.tensor([2.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(X[0], torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))
    assert float(X[1, 2]) == 3.0
    torch.testing.assert_close(G.project(X, K), uv)
    behind = G.project(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64), K)
    assert torch.all(torch.isfinite(behind))


def test_depth_from_box_ratio():
    # An object of size 0.2 at depth 1 with f=500 spans 100 px; at depth 2 with f=600 spans 60 px.
    d = G.depth_from_box_ratio(1.0, 100.0, 60.0, 500.0, 600.0)
    assert float(d) == pytest.approx(2.0)
    assert torch.isfinite(G.depth_from_box_ratio(1.0, 100.0, 0.0, 500.0, 500.0))


def test_crop_camera_rotation_points_axis_at_pixel():
    K = torch.tensor([[400.0, 0, 100], [0, 400.0, 80], [0, 0, 1]], dtype=torch.float64)
    uv = torch.tensor([150.0, 20.0], dtype=torch.float64)
    Rv = G.crop_camera_rotation(K, uv)
    ray = torch.linalg.solve(K, torch.tensor([150.0, 20.0, 1.0], dtype=torch.float64))
    z = Rv @ (ray / ray.norm())
    torch.testing.assert_close(z, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(G.crop_camera_rotation(K, torch.tensor([100.0, 80.0], dtype=torch.float64)),
                               torch.eye(3, dtype=torch.float64))  # fmt: skip
