"""Two-view rotation: essential matrix vs pure rotation, against closed-form ground truth and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dvmcli.rotation.matching import matching_confidence
from dvmcli.rotation.two_view import _kabsch_rays, _pair_picks, rays, solve_rotation

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


def scene(
    R: np.ndarray, t: np.ndarray, n: int = 200, seed: int = 0, noise: float = 0.0, outliers: float = 0.0
):
    """Points around the object at 4 m in the reference camera, seen by both cameras."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3)) * 0.6 + np.array([0, 0, 4.0])
    p0 = project(X, K)
    p1 = project(X @ R.T + t, K)
    p0 += rng.normal(scale=noise, size=p0.shape)
    p1 += rng.normal(scale=noise, size=p1.shape)
    k = int(outliers * n)
    p1[:k] = rng.uniform([0, 0], [640, 480], size=(k, 2))
    return p0, p1


def angle_deg(A, B) -> float:
    return float(np.degrees(Rotation.from_matrix(A @ B.T).magnitude()))


@pytest.mark.parametrize("solver, tol_deg", [("poselib", 1.0), ("opencv", 3.0)])
def test_orbit_rotation_is_recovered_with_noise_and_outliers(solver, tol_deg):
    """poselib's LO-RANSAC with refinement is the more accurate here (why it is the default)."""
    # The camera orbits the object by 30 deg about the vertical: rotation and translation.
    R = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    c = np.array([0, 0, 4.0])
    t = c - R @ c  # keeps the object centre at the same place in the query camera
    p0, p1 = scene(R, t, noise=0.5, outliers=0.3)
    sol = solve_rotation(p0, p1, K, K, solver=solver, threshold_px=1.5, seed=0)
    assert sol is not None and sol.model == "essential"
    assert angle_deg(sol.R, R) < tol_deg
    assert sol.inliers[60:].mean() > 0.9 and sol.inliers[:60].mean() < 0.2  # the outliers are found


def test_pure_rotation_wins_without_parallax():
    R = Rotation.from_euler("xyz", [5, -8, 12], degrees=True).as_matrix()
    p0, p1 = scene(R, np.zeros(3), noise=0.3)
    sol = solve_rotation(p0, p1, K, K)
    assert sol.model == "rotation" and angle_deg(sol.R, R) < 0.2


def test_the_rotation_model_samples_are_drawn_once_per_count():
    """The kept 2-point samples are the seeded draw itself: a pair's answer does not depend on
    which pairs came before it, and no caller can change the draw another gets."""
    for n, seed in ((8, 0), (57, 0), (57, 3), (300, 0)):
        rng = np.random.default_rng(seed)
        fresh = np.array([rng.choice(n, 2, replace=False) for _ in range(min(200, n * (n - 1) // 2))])
        kept = _pair_picks(n, seed)
        assert np.array_equal(kept, fresh) and kept is _pair_picks(n, seed)
        assert (kept[:, 0] != kept[:, 1]).all() and not kept.flags.writeable
    R = Rotation.from_euler("xyz", [5, -8, 12], degrees=True).as_matrix()
    p0, p1 = scene(R, np.zeros(3), noise=0.3, outliers=0.2)
    first = solve_rotation(p0, p1, K, K)
    solve_rotation(p1[:50], p0[:50], K, K)  # another pair in between
    again = solve_rotation(p0, p1, K, K)
    assert np.array_equal(first.R, again.R) and np.array_equal(first.inliers, again.inliers)


def test_the_same_image_twice_is_the_identity():
    p0, _ = scene(np.eye(3), np.zeros(3))
    sol = solve_rotation(p0, p0.copy(), K, K)
    assert sol.model == "rotation" and angle_deg(sol.R, np.eye(3)) < 1e-6
    assert sol.n_inliers == len(p0)
    assert matching_confidence(sol.n_inliers, len(p0)) > 0.9


def test_different_intrinsics_per_view():
    K1 = np.array([[800.0, 0, 300], [0, 790.0, 260], [0, 0, 1]])
    R = Rotation.from_euler("x", -20, degrees=True).as_matrix()
    c = np.array([0, 0, 4.0])
    rng = np.random.default_rng(3)
    X = rng.normal(size=(150, 3)) * 0.6 + c
    p0, p1 = project(X, K), project(X @ R.T + (c - R @ c), K1)
    sol = solve_rotation(p0, p1, K, K1)
    assert angle_deg(sol.R, R) < 0.1


def test_ray_kabsch_matches_scipy():
    rng = np.random.default_rng(1)
    b0 = rng.normal(size=(30, 3))
    b0 /= np.linalg.norm(b0, axis=1, keepdims=True)
    R = Rotation.random(random_state=2).as_matrix()
    b1 = b0 @ R.T + rng.normal(scale=0.01, size=b0.shape)
    ref, _ = Rotation.align_vectors(b1, b0)
    assert angle_deg(_kabsch_rays(b0, b1), ref.as_matrix()) < 1e-6
    assert np.linalg.det(_kabsch_rays(b0, -b0)) == pytest.approx(1.0)  # reflection fixed


def test_rays_are_unit_back_projections():
    p = np.array([[320.0, 240.0], [820.0, 240.0]])
    r = rays(p, K)
    np.testing.assert_allclose(r[0], [0, 0, 1])
    np.testing.assert_allclose(r[1], np.array([1, 0, 1]) / np.sqrt(2))


def test_too_few_or_bad_arguments():
    p0, p1 = scene(np.eye(3), np.zeros(3), n=5)
    assert solve_rotation(p0, p1, K, K) is None
    with pytest.raises(ValueError, match="valid names: poselib, opencv"):
        solve_rotation(p0, p1, K, K, solver="magic")


def test_confidence_rises_with_inliers_and_share():
    assert matching_confidence(0, 0) == 0.0
    assert matching_confidence(10, 100) < matching_confidence(60, 100) < matching_confidence(300, 400)
    assert matching_confidence(50, 200) < matching_confidence(50, 60)
    assert 0.0 <= matching_confidence(10**6, 10**6) <= 1.0
