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

__all__ = [
    "COMPOSED_TRAIN",
    "TRAIN_NAMED",
    "MeshAsset",
    "composed_meshes",
    "load_obj",
    "named_meshes",
    "normalise_mesh",
    "object_split",
    "procedural_meshes",
]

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

# More pybullet_data meshes, for the train split only: robot links, toys, parts. None is
# a test-split mesh or a copy of one (duck_vhacd, lego_vhacd, the urdf mug, teddy_vhacd
# and table_square are left out for that reason; planes, terrain and scenes too).
TRAIN_NAMED = {
    "cube": ("cube.obj", None),
    "sphere": ("sphere_smooth.obj", None),
    "tray": ("tray/tray_textured.obj", None),
    "stone": ("stone.obj", None),
    "toy-cube": ("toys/cube.obj", None),
    "shape-sorter": ("toys/shape_sorter.obj", None),
    "concave-box": ("toys/concave_box.obj", None),
    "toy-cylinder": ("toys/cylinder.obj", None),
    "prism": ("toys/prism.obj", None),
    "table-round": ("table/table.obj", None),
    "tmotor": ("quadruped/tmotor3.obj", None),
    "cone": ("racecar/meshes/cone.obj", None),
    "wheel": ("racecar/meshes/left_front_wheel.obj", None),
    "hokuyo": ("racecar/meshes/hokuyo.obj", None),
    **{f"laikago-{n}": (f"laikago/{f}.obj", None) for n, f in (
        ("chassis", "chassis"), ("upper-leg", "upper_leg_left"), ("lower-leg", "lower_leg3"),
        ("hip-motor", "hip_motor"))},
    **{f"{robot}-{part}": (f"{robot}/meshes/{part}.obj", None)
       for robot in ("a1", "aliengo") for part in ("trunk", "hip", "thigh", "calf")},
    **{f"cheetah-{n}": (f"mini_cheetah/meshes/mini_{n}.obj", None)
       for n in ("body", "abad", "upper_link", "lower_link")},
    **{f"panda-{n}": (f"franka_panda/meshes/visual/{n}.obj", None)
       for n in ("link1", "link2", "link3", "link4", "link5", "link6", "hand", "finger")},
    **{f"kuka-link{i}": (f"kuka_iiwa/meshes/link_{i}.obj", None) for i in range(8)},
}  # fmt: skip

COMPOSED_TRAIN = 400  # composed-primitive objects (composed_meshes) in the train split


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
    """pybullet_data's named meshes (:data:`NAMED` or :data:`TRAIN_NAMED`) by name (broken ones skipped)."""
    root = data_root()
    table = {**NAMED, **TRAIN_NAMED}
    out = []
    for n in names:
        obj, tex = table[n]
        a = _cached(n, root / obj, root / tex if tex else None, cache)
        if a is not None:
            out.append(a)
    return out


def _primitive(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A unit primitive ``(V (N,3), F (M,3))``, outward-facing: box, cylinder, cone or sphere."""
    if kind == "box":
        V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # fmt: skip
        return V, F
    if kind == "sphere":
        rows, cols = 10, 16
        th, ph = np.meshgrid(np.linspace(0, np.pi, rows + 1), np.linspace(0, 2 * np.pi, cols, endpoint=False),
                             indexing="ij")  # fmt: skip
        V = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
        F = []
        for i in range(rows):
            for j in range(cols):
                a, b = i * cols + j, i * cols + (j + 1) % cols
                F += [[a, a + cols, b], [b, a + cols, b + cols]]
        return V, np.array(F)
    n = 20  # cylinder or cone: a ring at each end plus two centre vertices
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    top_r = 1.0 if kind == "cylinder" else float(rng.uniform(0.0, 0.4))
    ring = np.stack([np.cos(ang), np.sin(ang)], 1)
    V = np.concatenate([np.c_[ring, -np.ones(n)], np.c_[ring * top_r, np.ones(n)], [[0, 0, -1], [0, 0, 1]]])
    F = []
    for j in range(n):
        k = (j + 1) % n
        F += [[j, k, n + k], [j, n + k, n + j], [2 * n, k, j], [2 * n + 1, n + j, n + k]]
    return V, np.array(F)


def composed_obj(index: int, dst: Path) -> Path:
    """Write composed-primitive object ``index`` as an OBJ (deterministic in ``index``).

    Two to four primitives (boxes, cylinders, cones, spheres) with random
    proportions and orientations, each touching the first: a shape family the
    procedural meshes lack (flat faces, straight edges, concave joints).
    """
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([index, 7919])
    Vs, Fs, off = [], [], 0
    for p in range(int(rng.integers(2, 5))):
        V, F = _primitive(str(rng.choice(["box", "box", "cylinder", "cone", "sphere"])), rng)
        V = V * rng.uniform(0.15, 0.7, 3)
        V = V @ Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix().T
        if p:
            d = rng.normal(size=3)
            V = V + d / np.linalg.norm(d) * rng.uniform(0.3, 0.7)
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    V, F = np.concatenate(Vs), np.concatenate(Fs)
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in V] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("\n".join(lines) + "\n")
    return dst


def composed_meshes(indices, cache: Path) -> list[MeshAsset]:
    """Composed-primitive objects (:func:`composed_obj`) by index, normalised like the others."""
    out = []
    for i in indices:
        src = cache / "composed-src" / f"comp-{i:04d}.obj"
        if not src.exists():
            composed_obj(i, src)
        a = _cached(f"comp-{i:04d}", src, None, cache)
        if a is not None:
            out.append(a)
    return out


def object_split(split: str) -> tuple[list[int], list[str]]:
    """The fixed object split: procedural indices and named meshes per split.

    ``train``: procedural 000-799, the :data:`TRAIN_NAMED` meshes and (not
    returned here) :data:`COMPOSED_TRAIN` composed-primitive objects.
    ``test``: procedural 800-999 and every :data:`NAMED` mesh (duck, mug,
    teddy, ...). The two never share an object.
    """
    if split == "train":
        return list(range(0, 800)), list(TRAIN_NAMED)
    if split == "test":
        return list(range(800, 1000)), list(NAMED)
    raise ValueError(f"unknown split {split!r}; valid names: test, train")
