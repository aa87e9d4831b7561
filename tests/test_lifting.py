"""Matches lifted into the voxel frame and solved with WCV (rotation/lifting.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dvmcli.rotation.lifting import LiftConfig, front_depth, lift_pixels, lifted_inliers, solve_with_matches
from dvmcli.rotation.network import voxel_grid

N = 8


def occupancy_with_surface(depth_index: np.ndarray) -> np.ndarray:
    """Logits ``(N^3,)``: column ``h N + w`` empty except a confident voxel at ``depth_index[h, w]``
    (-1: an empty column)."""
    occ = np.full((N, N, N), -12.0)
    for h in range(N):
        for w in range(N):
            if depth_index[h, w] >= 0:
                occ[depth_index[h, w], h, w] = 12.0
                occ[min(depth_index[h, w] + 2, N - 1), h, w] = 12.0  # a back surface must not count
    return occ.reshape(-1)


def test_front_depth_finds_the_first_occupied_voxel_of_each_column():
    rng = np.random.default_rng(0)
    d = rng.integers(-1, N, size=(N, N))
    z, mass = front_depth(occupancy_with_surface(d), N)
    levels = np.linspace(-1, 1, N)
    hit = d.reshape(-1) >= 0
    np.testing.assert_allclose(z[hit], levels[d.reshape(-1)[hit]], atol=1e-4)
    np.testing.assert_allclose(mass[hit], 1.0, atol=1e-4)
    np.testing.assert_allclose(mass[~hit], 0.0, atol=1e-4)


def test_token_centres_lift_onto_the_network_voxel_centres():
    S, p = 128, 16
    d = np.full((N, N), 3)
    hw = np.array([(h, w) for h in range(N) for w in range(N)])
    uv = (hw[:, ::-1] + 0.5) * p  # pixel (u, v) of token (h, w)'s centre
    xyz = lift_pixels(uv, occupancy_with_surface(d), S, N)
    grid = voxel_grid(N, dtype=torch.float64).numpy().T.reshape(N, N, N, 3)  # [d, h, w] -> (x, y, z)
    np.testing.assert_allclose(xyz, grid[3][hw[:, 0], hw[:, 1]], atol=1e-4)


def test_consistent_matches_give_the_rotation_despite_outliers():
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    a = rng.uniform(-0.8, 0.8, (60, 3))
    b = a @ R.T + np.array([0.05, -0.1, 0.02])
    bad = rng.random(60) < 0.3
    b[bad] = rng.uniform(-1, 1, (bad.sum(), 3))
    cfg = LiftConfig()
    inl = lifted_inliers(a, b, np.eye(3), cfg)  # the prior (identity) is wrong: RANSAC must find R
    assert inl[~bad].all() and inl[bad].sum() <= 1
    est = solve_with_matches(np.zeros((3, 3)), 1.0, a, b, inl & ~bad, cfg)
    ref, _ = Rotation.align_vectors(b[~bad] - b[~bad].mean(0), a[~bad] - a[~bad].mean(0))
    np.testing.assert_allclose(est, ref.as_matrix(), atol=1e-8)
    np.testing.assert_allclose(est, R, atol=1e-8)


def test_the_network_term_stays_when_the_matches_weigh_little():
    """H alone decides at match_weight 0; the matches alone when they outweigh H a millionfold."""
    R_net = Rotation.from_euler("y", 40, degrees=True).as_matrix()
    x = voxel_grid(N, dtype=torch.float64).numpy()
    H = x @ (R_net @ x).T  # the WCV cross-covariance of a perfect assignment
    R_m = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    a = np.random.default_rng(2).uniform(-1, 1, (20, 3))
    b = a @ R_m.T
    inl = np.ones(20, bool)
    only_net = solve_with_matches(H, 1.0, a, b, inl, LiftConfig(match_weight=0.0))
    np.testing.assert_allclose(only_net, R_net, atol=1e-8)
    only_m = solve_with_matches(H, 1.0, a, b, inl, LiftConfig(match_weight=1e9))
    np.testing.assert_allclose(only_m, R_m, atol=1e-6)
    both = solve_with_matches(H, 1.0, a, b, inl, LiftConfig(match_weight=1.0))
    ang = lambda A, B: np.degrees(Rotation.from_matrix(A @ B.T).magnitude())  # noqa: E731
    assert ang(both, R_net) > 0.01 and ang(both, R_m) > 0.01  # in between


def test_the_backend_uses_matches_only_when_enough_agree():
    from dvmcli.rotation.dvmnet import DVMNetRotation

    be = DVMNetRotation()
    S = be.input_size
    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (S, S, 3), dtype=np.uint8)
    K = np.array([[200.0, 0, S / 2], [0, 200.0, S / 2], [0, 0, 1]])
    p = rng.uniform(10, S - 10, (40, 2))
    alone = be(img, img.copy(), K, K)
    same = be(img, img.copy(), K, K, matches=(p, p.copy()))  # every match says "no motion"
    assert alone.source is None and same.source == "dvmnet+matches"
    ang = lambda R: np.degrees(Rotation.from_matrix(R).magnitude())  # noqa: E731
    assert ang(same.delta_R) <= ang(alone.delta_R) + 1e-6
    few = be(img, img.copy(), K, K, matches=(p[:2], p[:2]))
    assert few.source is None
    np.testing.assert_allclose(few.delta_R, alone.delta_R)


@pytest.mark.parametrize("bad", [{"inlier_voxels": 0.0}, {"min_inliers": 2}, {"match_weight": -1.0}])
def test_lift_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        LiftConfig(**bad)
