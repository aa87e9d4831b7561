"""Rotation and pinhole geometry, batched and differentiable (torch).

Conventions (see CONTRACT.md):
- Rotations are ``(..., 3, 3)`` matrices acting on column vectors, ``y = R @ x``.
- A pose ``(R, t)`` maps object coordinates to the camera frame (OpenCV axes:
  x right, y down, z forward): ``x_cam = R @ x_obj + t``.
- The relative rotation is ``delta_R = R_q @ R_r^T``, reference camera view to
  query camera view.
- Quaternions are ``(..., 4)`` in ``xyzw`` order (scipy, roma); axis-angle
  vectors are ``(..., 3)`` in radians. Angles returned by this module are in
  radians unless the function name ends in ``_deg``.
- Pixels ``(u, v)`` have their origin at the top-left corner of the top-left
  pixel, so the centre of pixel ``(i, j)`` is ``(j + 0.5, i + 0.5)``.

Every function works in float32 and float64 and keeps the input dtype.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "average_rotations_6d",
    "average_rotations_chordal",
    "axis_angle_to_matrix",
    "backproject",
    "crop_camera_rotation",
    "depth_from_box_ratio",
    "geodesic_angle",
    "geodesic_angle_deg",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "matrix_to_rotation_6d",
    "project",
    "quaternion_to_matrix",
    "rotation_6d_to_matrix",
    "special_procrustes",
    "weighted_procrustes",
]


def _normalize(v: Tensor, eps: float = 1e-12) -> Tensor:
    # Clamping the norm (rather than adding eps) keeps unit vectors exact while
    # giving zero vectors a finite result and finite gradients.
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


# --------------------------------------------------------------------------- 6D
def rotation_6d_to_matrix(d6: Tensor, convention: str = "rows") -> Tensor:
    """6D representation of Zhou et al. (CVPR 2019) to rotation matrices.

    Args:
        d6: ``(..., 6)``; two 3-vectors ``a1 = d6[..., :3]``, ``a2 = d6[..., 3:]``.
        convention: ``"rows"`` (PyTorch3D, the DVMNet code: ``a1, a2`` become the
            first two rows) or ``"columns"`` (the paper, roma's
            ``special_gramschmidt``: the first two columns).

    Returns:
        ``(..., 3, 3)`` rotation matrices (Gram-Schmidt, then a cross product).
    """
    if d6.shape[-1] != 6:
        raise ValueError(f"expected (..., 6), got {tuple(d6.shape)}")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    if convention == "rows":
        return torch.stack((b1, b2, b3), dim=-2)
    if convention == "columns":
        return torch.stack((b1, b2, b3), dim=-1)
    raise ValueError(f"unknown 6D convention {convention!r}; valid: 'rows', 'columns'")


def matrix_to_rotation_6d(R: Tensor, convention: str = "rows") -> Tensor:
    """Inverse of :func:`rotation_6d_to_matrix`: ``(..., 3, 3)`` to ``(..., 6)``."""
    if convention == "rows":
        return R[..., :2, :].reshape(*R.shape[:-2], 6)
    if convention == "columns":
        return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)
    raise ValueError(f"unknown 6D convention {convention!r}; valid: 'rows', 'columns'")


# ------------------------------------------------------------------ quaternions
def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` xyzw (normalised here) to ``(..., 3, 3)``."""
    x, y, z, w = _normalize(q).unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` xyzw, ``w >= 0``.

    Uses the largest of the four candidate denominators (Shepperd's method), so
    it is accurate near 180 degrees where the trace formula breaks down.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4*q_i^2 for i in (x, y, z, w); clamp because round-off can go negative.
    sq = torch.stack(
        (1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22),
        dim=-1,
    )
    r = torch.sqrt(sq.clamp_min(1e-20))
    a, b, c = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    xy, xz, yz = m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2]
    # Row i of this symmetric matrix is 4 q_i q; dividing by 2 |q_i| gives q.
    N = torch.stack(
        (
            torch.stack((sq[..., 0], xy, xz, a), -1),
            torch.stack((xy, sq[..., 1], yz, b), -1),
            torch.stack((xz, yz, sq[..., 2], c), -1),
            torch.stack((a, b, c, sq[..., 3]), -1),
        ),
        dim=-2,
    )
    cand = N / (2 * r[..., :, None])
    best = sq.argmax(dim=-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = _normalize(q)
    return torch.where(q[..., 3:4] < 0, -q, q)


# ------------------------------------------------------------------ axis-angle
def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation vectors ``(..., 3)`` (axis times angle, radians) to ``(..., 3, 3)``.

    Goes through the quaternion with a Taylor branch for small angles, so the
    result and its gradient are finite at zero.
    """
    theta = rotvec.norm(dim=-1, keepdim=True)
    half = 0.5 * theta
    small = theta < 1e-4
    # sin(h)/theta = 0.5 * sinc(h); torch.where on a safe denominator avoids NaN grads.
    safe = torch.where(small, torch.ones_like(theta), theta)
    k = torch.where(small, 0.5 - theta**2 / 48.0, torch.sin(half) / safe)
    q = torch.cat((rotvec * k, torch.cos(half)), dim=-1)
    return quaternion_to_matrix(q)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)``, angle in [0, pi]."""
    q = matrix_to_quaternion(R)
    xyz, w = q[..., :3], q[..., 3:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, w)
    small = s < 1e-6
    safe = torch.where(small, torch.ones_like(s), s)
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12), angle / safe)
    return xyz * scale


# -------------------------------------------------------------------- distances
def geodesic_angle(R1: Tensor, R2: Tensor) -> Tensor:
    """Geodesic distance ``(...)`` in radians between ``(..., 3, 3)`` rotations.

    ``2 asin(||R1 - R2||_F / (2 sqrt 2))``: exact for rotations and, unlike the
    arccos of the trace, accurate for small angles.
    """
    d = torch.linalg.matrix_norm(R1 - R2) / (2 * math.sqrt(2))
    # clamp, not torch.where: asin's gradient at 1 is inf, and where() would
    # still propagate NaN from the unused branch.
    return 2 * torch.asin(d.clamp(0.0, 1.0))


def geodesic_angle_deg(R1: Tensor, R2: Tensor) -> Tensor:
    """:func:`geodesic_angle` in degrees."""
    return torch.rad2deg(geodesic_angle(R1, R2))


# ------------------------------------------------------------------- Procrustes
def special_procrustes(M: Tensor) -> Tensor:
    """Closest rotation ``(..., 3, 3)`` to ``M`` in Frobenius norm (SVD, reflection fixed).

    Finite for any finite ``M``, including zero (which gives a valid rotation).
    """
    U, _, Vh = torch.linalg.svd(M)
    d = torch.det(U @ Vh)
    # Flip the last singular direction where U V^T would be a reflection.
    ones = torch.ones_like(d)
    D = torch.diag_embed(torch.stack((ones, ones, torch.where(d < 0, -ones, ones)), dim=-1))
    return U @ D @ Vh


def weighted_procrustes(
    x: Tensor, y: Tensor, weights: Tensor | None = None, center: str = "weighted"
) -> tuple[Tensor, Tensor]:
    """Rigid registration (Kabsch/Umeyama without scale) of point sets.

    Minimises ``sum_i w_i ||R x_i + t - y_i||^2``.

    Args:
        x: ``(..., N, 3)`` source points.
        y: ``(..., N, 3)`` target points.
        weights: ``(..., N)`` non-negative weights, or ``None`` for all ones.
        center: ``"weighted"`` (least-squares optimum), ``"unweighted"``
            (plain means, as in the DVMNet SVD head) or ``"none"`` (rotation
            only about the origin, like scipy's ``align_vectors``).

    Returns:
        ``R`` ``(..., 3, 3)`` and ``t`` ``(..., 3)`` with ``y ~ R x + t``.
        All-zero weights or degenerate (collinear, coincident) points still give
        a finite rotation; with zero weights it is the identity.
    """
    if x.shape != y.shape or x.shape[-1] != 3:
        raise ValueError(f"x and y must both be (..., N, 3); got {tuple(x.shape)}, {tuple(y.shape)}")
    if weights is None:
        weights = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device)
    w = weights.to(x.dtype).clamp_min(0)[..., None]  # (..., N, 1)
    if center == "weighted":
        wsum = w.sum(dim=-2, keepdim=True)
        # Zero total weight: fall back to plain means instead of dividing by zero.
        uniform = torch.full_like(w, 1.0 / x.shape[-2])
        wn = torch.where(wsum > 0, w / wsum.clamp_min(1e-30), uniform)
        cx, cy = (wn * x).sum(-2, keepdim=True), (wn * y).sum(-2, keepdim=True)
    elif center == "unweighted":
        cx, cy = x.mean(-2, keepdim=True), y.mean(-2, keepdim=True)
    elif center == "none":
        cx = cy = torch.zeros_like(x[..., :1, :])
    else:
        raise ValueError(f"unknown center {center!r}; valid: 'weighted', 'unweighted', 'none'")
    # H = sum_i w_i (y_i - cy)(x_i - cx)^T; the rotation is its polar factor.
    M = ((y - cy) * w).transpose(-1, -2) @ (x - cx)
    # Zero or tiny H would give an arbitrary rotation (and NaN gradients from the
    # SVD); a vanishing pull towards the identity makes that case the identity.
    scale = M.abs().amax(dim=(-1, -2), keepdim=True)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    M = M + eye * (1e-12 * scale + torch.finfo(x.dtype).tiny ** 0.5)
    R = special_procrustes(M)
    t = (cy - (R @ cx.transpose(-1, -2)).transpose(-1, -2)).squeeze(-2)
    return R, t


# -------------------------------------------------------------------- averaging
def average_rotations_6d(R: Tensor, weights: Tensor | None = None) -> Tensor:
    """Mean of ``(..., N, 3, 3)`` rotations by averaging 6D representations.

    The DVMNet++ estimate from sparse references: average the first two
    columns (the paper's 6D convention), then Gram-Schmidt. Returns ``(..., 3, 3)``.
    """
    d6 = matrix_to_rotation_6d(R, "columns")
    if weights is None:
        m = d6.mean(dim=-2)
    else:
        w = weights.to(R.dtype)[..., None]
        m = (d6 * w).sum(-2) / w.sum(-2).clamp_min(1e-12)
    return rotation_6d_to_matrix(m, "columns")


def average_rotations_chordal(R: Tensor, weights: Tensor | None = None) -> Tensor:
    """Chordal L2 mean of ``(..., N, 3, 3)`` rotations: the rotation closest in
    Frobenius norm to their weighted arithmetic mean. Returns ``(..., 3, 3)``."""
    if weights is None:
        M = R.mean(dim=-3)
    else:
        w = weights.to(R.dtype)[..., None, None]
        M = (R * w).sum(-3) / w.sum(-3).clamp_min(1e-12)
    return special_procrustes(M)


# ---------------------------------------------------------------------- pinhole
def backproject(uv: Tensor, K: Tensor, depth: Tensor | float = 1.0) -> Tensor:
    """Pixels ``(..., 2)`` to camera-frame points ``(..., 3)``: ``d K^-1 [u, v, 1]^T``.

    ``depth`` is the z coordinate (metres, or any unit), broadcast against
    ``uv[..., 0]``. With ``depth=1`` the result is the ray with ``z = 1``.
    """
    ones = torch.ones_like(uv[..., :1])
    h = torch.cat((uv, ones), dim=-1)[..., None]  # (..., 3, 1)
    ray = torch.linalg.solve(K.to(uv.dtype).expand(*uv.shape[:-1], 3, 3), h)[..., 0]
    depth = torch.as_tensor(depth, dtype=uv.dtype, device=uv.device)
    return ray * depth[..., None] if depth.dim() else ray * depth


def project(X: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points ``(..., 3)`` to pixels ``(..., 2)`` through ``K`` ``(3, 3)``.

    Points at or behind the camera (``z <= 0``) are divided by a tiny positive
    z instead, so the result stays finite (and far outside the image).
    """
    p = (K.to(X.dtype) @ X[..., None])[..., 0]
    z = p[..., 2:]
    z = torch.where(z > 1e-9, z, torch.full_like(z, 1e-9))
    return p[..., :2] / z


def depth_from_box_ratio(
    ref_depth: Tensor | float,
    ref_box_size: Tensor | float,
    query_box_size: Tensor | float,
    ref_focal: Tensor | float,
    query_focal: Tensor | float,
) -> Tensor:
    """Query depth from the reference depth and the apparent sizes of the object.

    An object of size S at depth d spans ``s = f S / d`` pixels, so
    ``d_q = d_r * (f_q / f_r) * (s_r / s_q)``. Sizes in pixels (use the same
    measure for both boxes, e.g. the longer side); depths in any one unit.
    """
    values = (ref_depth, ref_box_size, query_box_size, ref_focal, query_focal)
    dtype = next((v.dtype for v in values if isinstance(v, Tensor)), torch.float64)
    d_r, s_r, s_q, f_r, f_q = (torch.as_tensor(v, dtype=dtype) for v in values)
    return d_r * (f_q / f_r) * (s_r / s_q.clamp_min(1e-12))


def crop_camera_rotation(K: Tensor, center_uv: Tensor) -> Tensor:
    """Rotation ``(..., 3, 3)`` from a camera to the virtual camera that looks
    through pixel ``center_uv`` ``(..., 2)`` (its z axis on that pixel's ray).

    The minimal rotation taking the ray to +z: an object-centred crop is (nearly)
    that virtual camera's image, so ``R_virtual = Rv @ R`` for an object pose ``R``.
    """
    ray = _normalize(backproject(center_uv, K))
    z = torch.zeros_like(ray)
    z[..., 2] = 1.0
    axis = torch.linalg.cross(ray, z, dim=-1)  # |axis| = sin(angle)
    cos = (ray * z).sum(-1, keepdim=True)
    angle = torch.atan2(axis.norm(dim=-1, keepdim=True), cos)
    return axis_angle_to_matrix(_normalize(axis) * angle)
