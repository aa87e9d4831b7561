"""Pairs of object-centred crops from `dvm synth` views, with targets in crop frames.

Each view is cropped around its (jittered) ground-truth box exactly as the
pipeline crops detections (:func:`dvmcli.crop.crop_square`). The network sees
crops, so its target is the relative rotation between the two crops' virtual
cameras: ``dR_crop = Rv_q (R_q R_r^T) Rv_r^T`` (:func:`crop_camera_rotation`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from dvmcli.crop import crop_frame_rotation, crop_square

__all__ = ["PairSampler", "ViewSet", "roll_crop", "sample_surface", "voxel_points"]


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points ``(n, 3)`` uniformly (by area) on the triangles ``F`` ``(M, 3)`` of ``V`` ``(N, 3)``."""
    tri = V[F]  # (M, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        return V[rng.integers(len(V), size=n)]
    k = rng.choice(len(F), size=n, p=area / area.sum())
    a, b = rng.uniform(size=(2, n, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[k]
    return t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])


def voxel_points(P_cam: np.ndarray, t: np.ndarray, K_crop: np.ndarray, Rv: np.ndarray, size: int, n: int,
                 zbuf: int = 32, tol: float = 0.2) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Camera-frame points ``(P, 3)`` to the voxel frame of an ``n^3`` grid over a crop.

    ``x, y``: the crop pixel, scaled so token centres land on the grid's
    ``[-1, 1]`` voxel centres; ``z``: depth in the crop's virtual frame relative
    to the object origin ``t`` (camera frame), at the same scale as ``x`` at that
    depth. So ``R_crop`` (reference virtual camera -> query virtual camera) maps
    a point's reference coordinates to about its query ones. Returns the
    coordinates ``(P, 3)`` and visibility ``(P,)`` bool (front-most in a
    ``zbuf x zbuf`` z-buffer of the crop, within ``tol`` voxel units).
    """
    k = n / (n - 1)
    uvw = P_cam @ np.asarray(K_crop).T
    uv = uvw[:, :2] / uvw[:, 2:3]
    half = size / 2
    xy = (uv - half) / half * k
    z_c = float((Rv @ t)[2])
    z = ((P_cam @ Rv.T)[:, 2] - z_c) / z_c * K_crop[0, 0] / half * k
    xyz = np.concatenate([xy, z[:, None]], axis=1)
    cell = np.clip(((uv / size) * zbuf).astype(np.int64), 0, zbuf - 1)
    idx = cell[:, 1] * zbuf + cell[:, 0]
    zmin = np.full(zbuf * zbuf, np.inf)
    np.minimum.at(zmin, idx, z)
    inside = (np.abs(xy) <= 1).all(axis=1)
    return xyz, inside & (z <= zmin[idx] + tol)


def roll_crop(img: np.ndarray, mask: np.ndarray, theta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotate a square crop and its mask by ``theta`` (radians) about the centre.

    A pixel offset ``d`` from the centre moves to ``A d`` with ``A = [[c, -s], [s, c]]``
    (x right, y down), which is what rolling the camera by ``Rz(theta)`` does.
    Returns the crop, the mask and ``Rz(theta)`` ``(3, 3)``.
    """
    import cv2

    S = img.shape[0]
    c, s = np.cos(theta), np.sin(theta)
    A = np.array([[c, -s], [s, c]])
    ctr = np.array([S / 2, S / 2])
    M = np.hstack([A, (ctr - A @ ctr)[:, None]])
    M[:, 2] += 0.5 * M[:, :2].sum(axis=1) - 0.5  # corner-origin -> OpenCV pixel centres
    out = cv2.warpAffine(img, M, (S, S), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    m = cv2.warpAffine(mask, M, (S, S), flags=cv2.INTER_LINEAR, borderValue=0)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return out, m, Rz


@dataclass
class ViewSet:
    """All views of one or more synth folders, decoded into memory."""

    images: np.ndarray  # (V, S, S, 3) uint8 full renders
    masks: np.ndarray  # (V, S, S) uint8 {0, 255}
    R: np.ndarray  # (V, 3, 3) object -> camera
    K: np.ndarray  # (V, 3, 3)
    boxes: np.ndarray  # (V, 4) xyxy, pixels
    groups: list[np.ndarray]  # view indices per object
    t: np.ndarray | None = None  # (V, 3) object origin in the camera frame
    points: list[np.ndarray] | None = None  # per group: (P, 3) surface samples, object frame

    @classmethod
    def load(cls, folders: list[Path], limit_objects: int | None = None, surface_points: int = 0) -> ViewSet:
        """Views of ``folders``; with ``surface_points`` > 0 also that many samples on
        each object's mesh (``assets/<object>-*.obj``, written by `dvm synth`)."""
        rows = []
        for folder in folders:
            folder = Path(folder)
            for line in (folder / "views.jsonl").read_text().splitlines():
                r = json.loads(line)
                r["_dir"] = folder
                rows.append(r)
        objs = sorted({(str(r["_dir"]), r["object"]) for r in rows})
        if limit_objects is not None:
            objs = objs[:limit_objects]
        keep = set(objs)
        rows = [r for r in rows if (str(r["_dir"]), r["object"]) in keep]
        images = np.stack([np.asarray(Image.open(r["_dir"] / r["image"]).convert("RGB")) for r in rows])
        masks = np.stack([np.asarray(Image.open(r["_dir"] / r["mask"]).convert("L")) for r in rows])
        index: dict[tuple[str, str], list[int]] = {}
        for i, r in enumerate(rows):
            index.setdefault((str(r["_dir"]), r["object"]), []).append(i)
        keys = [k for k, v in index.items() if len(v) >= 2]
        groups = [np.asarray(index[k]) for k in keys]
        points = None
        if surface_points > 0:
            from dvmcli.synth.assets import load_obj

            rng = np.random.default_rng(0)
            points = []
            for folder, name in keys:
                found = sorted((Path(folder) / "assets").glob(f"{name}-*.obj"))
                if not found:
                    raise FileNotFoundError(f"{folder}/assets: no mesh for {name} (surface points need it)")
                V, F, _, _ = load_obj(found[0])
                points.append(sample_surface(V, F, surface_points, rng).astype(np.float64))
        return cls(
            images=images, masks=masks,
            R=np.asarray([r["R"] for r in rows], dtype=np.float64),
            K=np.asarray([r["K"] for r in rows], dtype=np.float64),
            boxes=np.asarray([r["bbox"] for r in rows], dtype=np.float64), groups=groups,
            t=np.asarray([r["t"] for r in rows], dtype=np.float64), points=points,
        )  # fmt: skip


class PairSampler:
    """Random same-object pairs as training batches (seeded, reproducible)."""

    def __init__(self, views: ViewSet, size: int, seed: int = 0, jitter: float = 0.08,
                 colour: float = 0.15) -> None:  # fmt: skip
        self.v, self.size = views, size
        self.rng = np.random.default_rng(seed)
        self.jitter = jitter  # box centre/size jitter, fraction of the box side
        self.colour = colour  # brightness/contrast jitter amplitude
        self.max_angle_deg = 180.0  # curriculum cap on the pairs' relative rotation
        self.roll_prob = 0.0  # chance of rolling the query crop in-plane by a random angle
        self.n_points = 0  # surface points per pair in each batch (needs ViewSet surface points)
        self.grid = size // 16  # voxels per side of the model the points are for
        # Relative rotation angles within each object's views, for the curriculum.
        self._angles = []
        for g in views.groups:
            R = views.R[g]
            tr = np.einsum("aij,bij->ab", R, R)  # trace(R_a R_b^T)
            self._angles.append(np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1))))

    def _crop(self, i: int, jitter: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.v.boxes[i]
        if jitter and self.jitter > 0:
            s = max(x1 - x0, y1 - y0)
            dx, dy = self.rng.uniform(-self.jitter, self.jitter, 2) * s
            k = 1 + self.rng.uniform(-self.jitter, self.jitter)
            cx, cy = 0.5 * (x0 + x1) + dx, 0.5 * (y0 + y1) + dy
            hw, hh = 0.5 * (x1 - x0) * k, 0.5 * (y1 - y0) * k
            x0, y0, x1, y1 = cx - hw, cy - hh, cx + hw, cy + hh
        img, cp = crop_square(self.v.images[i], (x0, y0, x1, y1), self.size)
        mask, _ = crop_square(self.v.masks[i], (x0, y0, x1, y1), self.size)
        Kc = cp.crop_K(self.v.K[i])
        return img, mask, crop_frame_rotation(Kc, self.size), Kc

    def batch(self, n: int, jitter: bool = True) -> dict[str, torch.Tensor]:
        """``ref``/``query`` uint8 ``(n, S, S, 3)``, masks ``(n, S, S)`` float, ``R`` ``(n, 3, 3)``
        crop-frame relative rotations, ``R_cam`` camera-frame ones."""
        refs, qs, mr, mq, Rs, Rc, pts = [], [], [], [], [], [], []
        for _ in range(n):
            gi = int(self.rng.integers(len(self.v.groups)))
            g = self.v.groups[gi]
            ia = int(self.rng.integers(len(g)))
            ang = self._angles[gi][ia].copy()
            ang[ia] = np.inf
            ok = np.flatnonzero(ang <= self.max_angle_deg)
            ib = int(self.rng.choice(ok)) if len(ok) else int(np.argmin(ang))
            a, b = g[ia], g[ib]
            ia, ma, Ra, Ka = self._crop(int(a), jitter)
            ib, mb, Rb, Kb = self._crop(int(b), jitter)
            Rz = np.eye(3)
            if jitter and self.roll_prob > 0 and self.rng.uniform() < self.roll_prob:
                # Rolling the query image about its centre is rolling its virtual camera:
                # R_q -> Rz(theta) R_q. Identity matching is then wrong, so features must
                # describe content, not position.
                ib, mb, Rz = roll_crop(ib, mb, float(self.rng.uniform(-np.pi, np.pi)))
                Rb = Rz @ Rb
            if self.v.points is not None and self.n_points > 0:
                X = self.v.points[gi][self.rng.choice(len(self.v.points[gi]), self.n_points, replace=False)]
                ta, tb = self.v.t[a], self.v.t[b]
                pa, va = voxel_points(X @ self.v.R[a].T + ta, ta, Ka, Ra, self.size, self.grid)
                pb, vb = voxel_points(X @ self.v.R[b].T + tb, tb, Kb, Rz.T @ Rb, self.size, self.grid)
                # A roll turns the query's x, y about the crop centre; depth is unchanged.
                pb = pb @ Rz.T
                pts.append(np.concatenate([pa, pb, va[:, None], vb[:, None]], axis=1))
            dR = self.v.R[b] @ self.v.R[a].T
            refs.append(ia)
            qs.append(ib)
            mr.append(ma)
            mq.append(mb)
            Rs.append(Rb @ dR @ Ra.T)
            Rc.append(dR)
        out = {
            "ref": torch.from_numpy(np.stack(refs)), "query": torch.from_numpy(np.stack(qs)),
            "ref_mask": torch.from_numpy(np.stack(mr)).float() / 255,
            "query_mask": torch.from_numpy(np.stack(mq)).float() / 255,
            "R": torch.from_numpy(np.stack(Rs)).float(), "R_cam": torch.from_numpy(np.stack(Rc)).float(),
        }  # fmt: skip
        if pts:
            # (n, P, 8): reference voxel xyz, query voxel xyz, visible in reference, in query.
            out["points"] = torch.from_numpy(np.stack(pts)).float()
        if jitter and self.colour > 0:
            for key in ("ref", "query"):
                x = out[key].float()
                gain = 1 + torch.empty(n, 1, 1, 1).uniform_(-self.colour, self.colour)
                bias = torch.empty(n, 1, 1, 1).uniform_(-self.colour, self.colour) * 255 * 0.5
                out[key] = (x * gain + bias).clamp(0, 255).to(torch.uint8)
        return out
