"""Meshes and textures that ship inside PyPI packages (pybullet_data), made renderable.

pybullet_data's procedural ``random_urdfs`` meshes have no UVs or normals, so
every mesh is rewritten once into a cache folder as a normalised OBJ: centred
on its bounding-box centre, bounding-sphere radius 1, per-vertex normals, and
UVs (its own where it has them, else a box projection).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["MeshAsset", "load_obj", "named_meshes", "normalise_mesh", "object_split", "procedural_meshes"]

# Named meshes with their own textures or UVs (RENDERING.md); kept for the test split.
NAMED = {
    "duck": ("duck.obj", "duckCM.png"),
    "soccerball": ("soccerball.obj", None),
    "torus": ("torus/torus_textured.obj", None),
    "domino": ("domino/domino.obj", "domino/domino.jpg"),
    "jenga": ("jenga/jenga.obj", "jenga/jenga.png"),
    "lego": ("lego/lego.obj", None),
    "table": ("table_square/table.obj", None),
    "teddy": ("teddy2_VHACD_CHs.obj", None),
    "bunny": ("bunny.obj", None),
    "mug": ("objects/mug.obj", None),
}


@dataclass(frozen=True)
class MeshAsset:
    name: str  # stable object name, e.g. "proc-0042" or "duck"
    obj_path: Path  # normalised OBJ (radius 1, centred)
    texture: Path | None  # the mesh's own texture, if it has one
    vertices: np.ndarray  # (N, 3) normalised vertices, for ground-truth checks


def data_root() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def load_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Vertices ``(N,3)``, triangle vertex indices ``(M,3)``, UVs ``(T,2)`` and
    triangle UV indices ``(M,3)`` (the last two None without UVs)."""
    V, VT, F, FT = [], [], [], []
    for line in Path(path).read_text(errors="replace").splitlines():
        if line.startswith("v "):
            V.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("vt "):
            VT.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("f "):
            corners = [c.split("/") for c in line.split()[1:]]
            vi = [int(c[0]) for c in corners]
            ti = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
            for k in range(1, len(vi) - 1):  # fan triangulation
                F.append([vi[0], vi[k], vi[k + 1]])
                FT.append([ti[0], ti[k], ti[k + 1]])
    Va = np.asarray(V, dtype=np.float64)
    Fa = np.asarray(F, dtype=np.int64)
    Fa = np.where(Fa < 0, Fa + len(Va), Fa - 1)
    has_uv = len(VT) > 0 and all(min(t) != 0 for t in FT)
    if not has_uv:
        return Va, Fa, None, None
    Ta = np.asarray(FT, dtype=np.int64)
    Ta = np.where(Ta < 0, Ta + len(VT), Ta - 1)
    return Va, Fa, np.asarray(VT, dtype=np.float64), Ta


def box_uvs(V: np.ndarray, F: np.ndarray, face_normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box projection: each triangle takes UVs from the two axes its normal is most across.

    ``V`` ``(N,3)`` in the unit ball, ``F`` ``(M,3)``; returns UVs ``(3M,2)`` in [0, 1]
    and per-corner UV indices ``(M,3)``. Unlike a spherical projection it does not
    collapse at the poles, so a texture keeps its scale over the whole surface.
    """
    axis = np.abs(face_normals).argmax(1)  # (M,)
    plane = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # the two other axes
    corners = V[F]  # (M, 3, 3)
    uv = np.take_along_axis(corners, plane[:, None, :].repeat(3, 1), axis=2)  # (M, 3, 2)
    # Opposite faces of the box get mirrored offsets, so they do not show the same patch.
    sign = np.sign(np.take_along_axis(face_normals, axis[:, None], 1))  # (M, 1)
    uv = 0.5 + 0.5 * uv * sign[:, :, None]
    return np.clip(uv.reshape(-1, 2), 0.0, 1.0), np.arange(3 * len(F)).reshape(-1, 3)


def normalise_mesh(src: Path, dst: Path) -> np.ndarray | None:
    """Write the normalised OBJ of ``src`` to ``dst``; return its vertices, or None if unusable."""
    V, F, UV, FT = load_obj(src)
    if len(V) < 4 or len(F) < 4 or not np.all(np.isfinite(V)):
        return None
    used = np.unique(F)
    lo, hi = V[used].min(0), V[used].max(0)
    V = V - 0.5 * (lo + hi)
    r = np.linalg.norm(V[used], axis=1).max()
    if not r > 0:
        return None
    V = V / r
    # Area-weighted vertex normals.
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], fn)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    if UV is None:
        UV, FT = box_uvs(V, F, fn)
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in V]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in UV]
    lines += [f"vn {a:.6f} {b:.6f} {c:.6f}" for a, b, c in N]
    lines += [
        "f " + " ".join(f"{f[k] + 1}/{t[k] + 1}/{f[k] + 1}" for k in range(3))
        for f, t in zip(F, FT, strict=True)
    ]
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(dst)
    return V[used].astype(np.float32)


def _cached(name: str, src: Path, texture: Path | None, cache: Path) -> MeshAsset | None:
    # The version in the key makes caches from before box UVs regenerate.
    key = hashlib.sha1(f"{src}|box-uv-1".encode()).hexdigest()[:8]
    dst = cache / f"{name}-{key}.obj"
    vfile = dst.with_suffix(".npy")
    if dst.exists() and vfile.exists():
        return MeshAsset(name, dst, texture, np.load(vfile))
    V = normalise_mesh(src, dst)
    if V is None:
        return None
    np.save(vfile, V)
    return MeshAsset(name, dst, texture, V)


def procedural_meshes(indices, cache: Path) -> list[MeshAsset]:
    """pybullet_data's ``random_urdfs/NNN/NNN.obj`` meshes by index (broken ones skipped)."""
    root = data_root() / "random_urdfs"
    out = []
    for i in indices:
        a = _cached(f"proc-{i:03d}", root / f"{i:03d}" / f"{i:03d}.obj", None, cache)
        if a is not None:
            out.append(a)
    return out


def named_meshes(names, cache: Path) -> list[MeshAsset]:
    root = data_root()
    out = []
    for n in names:
        obj, tex = NAMED[n]
        a = _cached(n, root / obj, root / tex if tex else None, cache)
        if a is not None:
            out.append(a)
    return out


def object_split(split: str) -> tuple[list[int], list[str]]:
    """The fixed object split: procedural indices and named meshes per split.

    ``train``: procedural 000-799. ``test``: procedural 800-999 and every
    named mesh (duck, mug, teddy, ...). The two never share an object.
    """
    if split == "train":
        return list(range(0, 800)), []
    if split == "test":
        return list(range(800, 1000)), list(NAMED)
    raise ValueError(f"unknown split {split!r}; valid names: test, train")
