"""`dvm synth`: object-centred views and cluttered scenes with exact ground truth.

Layout of ``OUT_DIR``::

    meta.json            arguments, split, objects, counts, timing
    views.jsonl          one line per view: object, image, mask, R, t, K, bbox
    views/<obj>/NNN.png  rendered view;  views/<obj>/NNN_mask.png  object mask
    pairs.jsonl, gt.jsonl  CONTRACT pairs (views of one object) and their truth
    scenes.jsonl, scenes/NNNN.png  cluttered scenes for the detector (boxes, prompts)
    scenes/NNNN_labels.png  instance masks (i + 1: target i; 100 + j: other objects; 0: none)
    scene_pairs.jsonl, scene_gt.jsonl  a view of each target -> its scene (detector pairs)
    assets/              normalised meshes and textures (a cache)

Views follow a camera orbit around each object, as in CO3D captures: the
object->camera rotation is ``R = Rz(roll) Rx(elevation) Ry(azimuth) R0`` with
``R0`` a random base orientation per object. Every task is seeded from
``(seed, task)``, so the output does not depend on how work is split over
processes.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from dvmcli.synth.assets import (
    COMPOSED_TRAIN,
    MeshAsset,
    composed_meshes,
    named_meshes,
    object_split,
    procedural_meshes,
)
from dvmcli.synth.render import Light, Renderer

__all__ = [
    "SynthConfig", "colour_name", "composite", "make_backgrounds", "make_scene_pairs", "make_textures",
    "mask_box", "photo_sources", "rot_x", "rot_y", "rot_z", "synthesise",
]  # fmt: skip

BASIC_COLOURS = {  # name -> RGB in [0, 1]; a small table users say in prompts
    "red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.2), "blue": (0.1, 0.25, 0.85),
    "yellow": (0.95, 0.85, 0.1), "orange": (0.95, 0.5, 0.05), "purple": (0.55, 0.15, 0.7),
    "pink": (0.95, 0.5, 0.7), "brown": (0.5, 0.3, 0.12), "white": (0.95, 0.95, 0.95),
    "grey": (0.5, 0.5, 0.5), "black": (0.12, 0.12, 0.12), "cyan": (0.1, 0.8, 0.85),
}  # fmt: skip


SCENE_STYLES = ("studio", "tabletop")
TABLETOP_SIZE = (640, 480)  # width, height of a tabletop scene, px
MAX_OCCLUSION = 0.7  # targets hidden more than this are not made into detector pairs
TABLETOP_SCALES = (0.6, 0.8, 1.0, 1.3)  # object sizes on a table (each one is a body per mesh, so few)


@dataclass(frozen=True)
class SynthConfig:
    """What `dvm synth` renders."""

    split: str = "train"  # object split: "train" or "test" (never share an object)
    objects: int = 50  # number of objects drawn from the split
    views: int = 8  # orbit views per object
    pairs_per_object: int = 8  # (ref, query) pairs per object in pairs.jsonl
    # Pairs only of views at most this many degrees of relative rotation apart (None: any). Uniform
    # pairs average ~97 deg, where no matcher answers, so near-view losses drown in them.
    max_angle_deg: float | None = None
    size: int = 128  # image side, pixels (square images)
    scenes: int = 0  # cluttered detector scenes
    seed: int = 0  # everything follows from this
    workers: int = 2  # processes
    max_elevation_deg: float = 40.0  # orbit elevation range is +- this
    roll_deg: float = 10.0  # std of the camera roll
    occluders: bool = True  # sometimes put a distractor in front of the object
    textured_share: float = 0.85  # objects without a texture of their own that get an image texture
    # "studio": square scenes of 2-4 targets on a flat background, 2 x size px; "tabletop": photo-like
    # 640x480 scenes (dvmcli.synth.tabletop) of 5-15 objects resting on a textured table, shadows,
    # occlusion up to 70%, distractors that share a target's colour or shape, a camera model.
    scene_style: str = "studio"

    def __post_init__(self) -> None:
        if self.max_angle_deg is not None and not 0 < self.max_angle_deg <= 180:
            raise ValueError(f"max_angle_deg must be in (0, 180], got {self.max_angle_deg}")
        if self.scene_style not in SCENE_STYLES:
            raise ValueError(f"unknown scene style {self.scene_style!r}; valid: {', '.join(SCENE_STYLES)}")


def colour_name(rgb) -> str:
    """Nearest name in :data:`BASIC_COLOURS` for an RGB in [0, 1]."""
    c = np.asarray(rgb[:3], dtype=np.float64)
    return min(BASIC_COLOURS, key=lambda n: float(np.sum((np.asarray(BASIC_COLOURS[n]) - c) ** 2)))


def shape_word(vertices: np.ndarray) -> str:
    """'elongated', 'flat' or 'compact' from the spread of the mesh along its principal axes."""
    v = np.asarray(vertices, dtype=np.float64)
    s = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov((v - v.mean(0)).T)), 0))[::-1]  # descending
    if s[0] > 2.2 * s[1]:
        return "elongated"
    if s[2] < 0.4 * s[1]:
        return "flat"
    return "compact"


def prompt_for(name: str, colour: str | None, vertices: np.ndarray) -> str:
    """A text prompt from colour and shape: 'red duck', 'blue flat object'."""
    noun = name if not name.startswith("proc-") else f"{shape_word(vertices)} object"
    return f"{colour} {noun}" if colour else noun


def photo_sources() -> list[Path]:
    """Photos that ship inside installed wheels (scikit-image's and matplotlib's sample data).

    Found without importing the packages; none of them is the texture of a
    test-split mesh. Empty when neither package is installed.
    """
    import importlib.util

    out = []
    for pkg, sub, names in (
        ("skimage", "data", ("astronaut.png", "brick.png", "chelsea.png", "coffee.png", "color.png",
                             "grass.png", "gravel.png", "hubble_deep_field.jpg", "ihc.png", "logo.png",
                             "motorcycle_left.png", "retina.jpg", "rocket.jpg", "camera.png", "text.png",
                             "page.png", "coins.png", "moon.png")),
        ("matplotlib", "mpl-data/sample_data", ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png")),
    ):  # fmt: skip
        try:
            spec = importlib.util.find_spec(pkg)
        except (ImportError, ValueError):
            continue
        if spec is None or not spec.submodule_search_locations:
            continue
        root = Path(list(spec.submodule_search_locations)[0]) / sub
        out += [root / n for n in names if (root / n).is_file()]
    return out


def _photo_texture(rng: np.random.Generator, photo: Path, size: int) -> np.ndarray:
    """A random crop of a photo, turned, flipped, colour-shifted and contrast-stretched, (size, size, 3)."""
    img = np.asarray(Image.open(photo).convert("RGB"), dtype=np.float32) / 255
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.3, 1.0))
    y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
    img = np.rot90(img[y : y + side, x : x + side], int(rng.integers(4)))
    if rng.uniform() < 0.5:
        img = img[:, ::-1]
    img = np.asarray(Image.fromarray((img * 255).astype(np.uint8)).resize((size, size), Image.BILINEAR)) / 255
    if rng.uniform() < 0.5:
        img = img[..., rng.permutation(3)]  # another colour scheme, same structure
    lo, hi = np.percentile(img, [2, 98])
    return np.clip((img - lo) / max(hi - lo, 1e-3), 0, 1)


def make_textures(folder: Path, n: int, seed: int, size: int = 256) -> list[Path]:
    """Textures: procedural (stripes, checks, blobs, noise, colour cells) and photo crops.

    Half are photo crops where :func:`photo_sources` finds photos; every texture is
    stretched to full contrast, since learned features need appearance to match.
    """
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    photos = photo_sources()
    out = []
    yy, xx = np.mgrid[0:size, 0:size] / size
    for i in range(n):
        path = folder / f"tex{i:03d}.png"
        out.append(path)
        # One dark and one light colour: two-colour patterns keep their contrast.
        c1, c2 = rng.uniform(0, 0.35, 3), rng.uniform(0.65, 1, 3)
        if rng.uniform() < 0.5:
            c1, c2 = c2, c1
        kind = i % 10
        f = rng.uniform(2, 10)
        th = rng.uniform(0, np.pi)
        photo = photos[int(rng.integers(len(photos)))] if photos else None
        if path.exists():
            continue
        if kind >= 5 and photo is not None:
            Image.fromarray((_photo_texture(rng, photo, size) * 255).astype(np.uint8)).save(path)
            continue
        u = xx * np.cos(th) + yy * np.sin(th)
        if kind == 0:
            t = (np.sin(2 * np.pi * f * u) > 0).astype(float)
        elif kind == 1:
            t = ((np.floor(xx * f) + np.floor(yy * f)) % 2).astype(float)
        elif kind == 2:
            t = np.zeros((size, size))
            for _ in range(12):
                cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.03, 0.15)
                t = np.maximum(t, ((xx - cx) ** 2 + (yy - cy) ** 2 < r * r).astype(float))
        elif kind == 3:
            small = rng.uniform(0, 1, (8, 8))
            t = (
                np.asarray(
                    Image.fromarray((small * 255).astype(np.uint8)).resize((size, size), Image.BICUBIC)
                )
                / 255
            )
        else:  # colour cells (Voronoi): many colours, sharp edges, no repetition
            pts = rng.uniform(0, 1, (40, 2))
            cols = rng.uniform(0, 1, (40, 3))
            d = (xx[..., None] - pts[:, 0]) ** 2 + (yy[..., None] - pts[:, 1]) ** 2
            Image.fromarray((cols[d.argmin(-1)] * 255).astype(np.uint8)).save(path)
            continue
        img = (c1[None, None] * t[..., None] + c2[None, None] * (1 - t[..., None])) * 255
        Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(path)
    return out


def make_backgrounds(n: int, size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Procedural backgrounds (gradients, noise, rectangles), ``(size, size, 3)`` uint8."""
    out = []
    yy, xx = np.mgrid[0:size, 0:size] / size
    for _ in range(n):
        a, b = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
        th = rng.uniform(0, 2 * np.pi)
        g = (xx * np.cos(th) + yy * np.sin(th) + 1.5) / 3.0
        img = a[None, None] * g[..., None] + b[None, None] * (1 - g[..., None])
        small = rng.normal(0, 0.08, (16, 16, 3))
        img += (
            np.asarray(
                Image.fromarray(((small + 0.5).clip(0, 1) * 255).astype(np.uint8)).resize(
                    (size, size), Image.BICUBIC
                )
            )
            / 255
            - 0.5
        )  # noqa: E501
        for _ in range(rng.integers(0, 5)):
            x0, y0 = rng.uniform(0, 1, 2)
            w, h = rng.uniform(0.05, 0.4, 2)
            img[(xx > x0) & (xx < x0 + w) & (yy > y0) & (yy < y0 + h)] = rng.uniform(0, 1, 3)
        out.append((np.clip(img, 0, 1) * 255).astype(np.uint8))
    return out


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform rotation (normalised Gaussian quaternion)."""
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def random_K(rng: np.random.Generator, size: int) -> np.ndarray:
    f = size * rng.uniform(0.9, 1.8)
    c = size / 2 + rng.normal(0, size * 0.01, 2)
    return np.array([[f, 0, c[0]], [0, f * rng.uniform(0.98, 1.02), c[1]], [0, 0, 1]])


def random_light(rng: np.random.Generator) -> Light:
    d = rng.normal(size=3)
    d[2] = -abs(d[2])  # light from the camera side, mostly
    return Light(
        direction=tuple(float(v) for v in d / np.linalg.norm(d)),
        colour=tuple(float(v) for v in rng.uniform(0.8, 1.0, 3)),
        ambient=float(rng.uniform(0.2, 0.7)), diffuse=float(rng.uniform(0.3, 1.0)),
        specular=float(rng.uniform(0.0, 0.6)),
    )  # fmt: skip


def place(rng: np.random.Generator, K: np.ndarray, size: int, frac=(0.3, 0.6), offset=0.12) -> np.ndarray:
    """Translation ``(3,)`` putting a radius-1 object at a random depth and pixel."""
    radius_px = size * rng.uniform(*frac) / 2
    depth = K[0, 0] / radius_px
    uv = np.array([size / 2, size / 2]) + rng.uniform(-offset, offset, 2) * size
    ray = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    return ray * depth


def mask_box(mask: np.ndarray) -> list[float] | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


def composite(rgb: np.ndarray, labels: np.ndarray, bg: np.ndarray) -> np.ndarray:
    out = bg.copy()
    fg = labels >= 0
    out[fg] = rgb[fg]
    return out


class _Worker:
    """Per-process state: a renderer, assets, textures."""

    def __init__(self, out: Path, cfg: SynthConfig, assets: dict):
        self.out, self.cfg = out, cfg
        self.objects, self.textures, self.distractors = (
            assets["objects"],
            assets["textures"],
            assets["distractors"],
        )
        self.r = Renderer()
        self.photos = photo_sources()

    def appearance(self, rng: np.random.Generator, asset: MeshAsset) -> dict:
        if asset.texture is not None and rng.uniform() < 0.8:
            return {"texture": asset.texture, "rgba": (1, 1, 1, 1)}
        if rng.uniform() < self.cfg.textured_share:
            # Image textures at full strength: appearance to correspond across views.
            return {"texture": self.textures[rng.integers(len(self.textures))], "rgba": (1, 1, 1, 1)}
        name = rng.choice(list(BASIC_COLOURS))
        base = np.clip(np.asarray(BASIC_COLOURS[name]) + rng.normal(0, 0.05, 3), 0, 1)
        return {"texture": None, "rgba": (*base.tolist(), 1.0), "colour": str(name)}

    def look(self, index: int) -> dict:
        """The appearance of object ``index``: the same in its views and in every scene."""
        return self.appearance(np.random.default_rng([self.cfg.seed, 4, index]), self.objects[index])

    def views(self, task: int) -> list[dict]:
        cfg, size = self.cfg, self.cfg.size
        rng = np.random.default_rng([cfg.seed, 1, task])
        asset = self.objects[task]
        look = self.look(task)
        R0 = random_rotation(rng)
        folder = self.out / "views" / asset.name
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for v in range(cfg.views):
            az = rng.uniform(0, 2 * np.pi)
            el = np.deg2rad(rng.uniform(-cfg.max_elevation_deg, cfg.max_elevation_deg))
            roll = np.deg2rad(rng.normal(0, cfg.roll_deg))
            R = rot_z(roll) @ rot_x(el) @ rot_y(az) @ R0
            K = random_K(rng, size)
            t = place(rng, K, size, frac=(0.45, 0.75), offset=0.1)
            obs = [{"mesh": asset.obj_path, "R": R, "t": t, **look}]
            if cfg.occluders and rng.uniform() < 0.25:
                d = self.distractors[rng.integers(len(self.distractors))]
                # In front of the object, off to one side, small: a partial occluder.
                s = rng.uniform(0.6, 0.8)
                side = rng.uniform(-1, 1, 2) * 0.9 * s
                tt = t * s + np.array([side[0], side[1], 0.0])
                obs.append({"mesh": d.obj_path, "R": random_rotation(rng), "t": tt, "scale": 0.35,
                            **self.appearance(rng, d)})  # fmt: skip
            rgb, labels = self.r.render(obs, K, size, size, random_light(rng))
            mask = labels == 0
            box = mask_box(mask)
            if box is None or mask.sum() < 20:
                continue
            bg = make_backgrounds(1, size, rng)[0]
            img = composite(rgb, labels, bg)
            name = f"{v:03d}"
            Image.fromarray(img).save(folder / f"{name}.png")
            Image.fromarray(mask.astype(np.uint8) * 255).save(folder / f"{name}_mask.png")
            rows.append({
                "object": asset.name, "view": v, "image": f"views/{asset.name}/{name}.png",
                "mask": f"views/{asset.name}/{name}_mask.png", "R": R.tolist(), "t": t.tolist(),
                "K": K.tolist(), "bbox": box, "colour": look.get("colour"),
                "prompt": prompt_for(asset.name, look.get("colour"), asset.vertices),
            })  # fmt: skip
        return rows

    def scene(self, task: int) -> dict:
        """A cluttered scene: 2-4 targets of the split (each with its views' appearance),
        0-2 distractors that are no target, sometimes an occluder, on a procedural or
        photo background (:meth:`tabletop_scene` for ``scene_style="tabletop"``)."""
        if self.cfg.scene_style == "tabletop":
            return self.tabletop_scene(task)
        cfg, size = self.cfg, self.cfg.size * 2
        rng = np.random.default_rng([cfg.seed, 2, task])
        K = random_K(rng, size)
        n = int(rng.integers(2, 5))
        picks = rng.choice(len(self.objects), size=min(n, len(self.objects)), replace=False)
        obs, meta = [], []
        for i in picks:
            a = self.objects[int(i)]
            look = self.look(int(i))
            t = place(rng, K, size, frac=(0.12, 0.45), offset=0.35)
            obs.append({"mesh": a.obj_path, "R": random_rotation(rng), "t": t, **look})
            meta.append({"object": a.name, "prompt": prompt_for(a.name, look.get("colour"), a.vertices)})
        for _ in range(int(rng.integers(0, 3))):
            d = self.distractors[rng.integers(len(self.distractors))]
            t = place(rng, K, size, (0.1, 0.3), 0.4)
            obs.append({"mesh": d.obj_path, "R": random_rotation(rng), "t": t, **self.appearance(rng, d)})
        if rng.uniform() < 0.3:
            # A small object in front of a target: a partial occluder.
            tt = obs[0]["t"]
            s = rng.uniform(0.6, 0.8)
            side = rng.uniform(-1, 1, 2) * 0.9 * s
            d = self.distractors[rng.integers(len(self.distractors))]
            t = tt * s + np.array([side[0], side[1], 0.0])
            obs.append({"mesh": d.obj_path, "R": random_rotation(rng), "scale": 0.35, "t": t,
                        **self.appearance(rng, d)})  # fmt: skip
        rgb, labels = self.r.render(obs, K, size, size, random_light(rng))
        if self.photos and rng.uniform() < 0.5:
            photo = self.photos[int(rng.integers(len(self.photos)))]
            bg = (_photo_texture(rng, photo, size) * 255).astype(np.uint8)
        else:
            bg = make_backgrounds(1, size, rng)[0]
        img = composite(rgb, labels, bg)
        path = self.out / "scenes" / f"{task:04d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(path)
        # Instance masks: i + 1 for target i, 100 + j for the other objects, 0 for background.
        lab = np.where(labels < 0, 0, np.where(labels < len(meta), labels + 1, labels - len(meta) + 100))
        Image.fromarray(lab.astype(np.uint8)).save(path.with_name(f"{task:04d}_labels.png"))
        targets = []
        for i, m in enumerate(meta):
            box = mask_box(labels == i)
            if box is not None:
                targets.append({**m, "bbox": box, "mask_value": i + 1, "R": obs[i]["R"].tolist(),
                                "t": obs[i]["t"].tolist(), "pixels": int((labels == i).sum())})  # fmt: skip
        return {
            "id": f"scene-{task:04d}",
            "image": f"scenes/{task:04d}.png",
            "masks": f"scenes/{task:04d}_labels.png",
            "K": K.tolist(),
            "targets": targets,
        }

    def _tabletop_specs(self, rng: np.random.Generator, n_total: int, n_targets: int) -> list[tuple]:
        """What stands on a table: ``(asset, look, is_target, index of the target it stands in front
        of or None)``, the targets first, then occluders for some of them, then distractors."""
        picks = [int(i) for i in rng.choice(len(self.objects), size=n_targets, replace=False)]
        specs = []
        for i in picks:
            specs.append((self.objects[i], self.look(i), True, None))
        for k in range(n_targets):
            if rng.uniform() < 0.6:  # an object right in front of this target: occlusion up to most of it
                d = self.distractors[rng.integers(len(self.distractors))]
                specs.append((d, self.appearance(rng, d), False, k))
        others = [i for i in range(len(self.objects)) if i not in picks]
        for _ in range(max(0, n_total - len(specs))):
            u = rng.uniform()
            if u < 0.3:  # another object in a target's colour or texture
                d = self.distractors[rng.integers(len(self.distractors))]
                specs.append((d, specs[int(rng.integers(n_targets))][1], False, None))
            elif u < 0.5:  # a target's shape in another appearance
                a = specs[int(rng.integers(n_targets))][0]
                specs.append((a, self.appearance(rng, a), False, None))
            elif u < 0.75 and others:
                j = others[int(rng.integers(len(others)))]
                specs.append((self.objects[j], self.look(j), False, None))
            else:
                d = self.distractors[rng.integers(len(self.distractors))]
                specs.append((d, self.appearance(rng, d), False, None))
        return specs

    def tabletop_scene(self, task: int) -> dict:
        """A photo-like tabletop (:mod:`dvmcli.synth.tabletop`): 5-15 objects resting on a textured
        table, 2-4 of them targets; the others are split objects, procedural shapes, or copies of a
        target's colour or shape on another object; cast shadows; the camera model on top. Each
        target records its occlusion (1 - visible / unoccluded pixels inside the image)."""
        from dvmcli.synth import tabletop as tt

        cfg = self.cfg
        W, H = TABLETOP_SIZE
        rng = np.random.default_rng([cfg.seed, 6, task])
        cam = tt.table_camera(rng, W, H, object_px=rng.uniform(30, 100))
        hits = cam.table_hits()
        half_side = float(np.nanmax(np.abs(hits[..., :2]))) if np.isfinite(hits).any() else 10.0
        half_side = min(half_side, 2 * np.linalg.norm(cam.centre)) * rng.uniform(0.5, 1.2)
        n_total = int(rng.integers(5, 16))
        n_targets = min(int(rng.integers(2, 5)), len(self.objects))
        specs = self._tabletop_specs(rng, n_total, n_targets)
        obs, meta, placed, world = [], [], {}, []
        for n, (asset, look, is_target, front_of) in enumerate(specs):
            scale = float(rng.choice(TABLETOP_SCALES))
            R_w = random_rotation(rng)
            if front_of is not None and front_of not in placed:
                continue
            xy = _table_spot(rng, cam, hits, half_side, placed, scale, front_of)
            if xy is None:
                continue  # no room left: one object fewer
            placed[n] = (xy, scale)
            p = tt.rest_on_table(asset.vertices, R_w, scale, xy)
            world.append(asset.vertices @ R_w.T * scale + p)  # in the world, for its shadow
            obs.append({"mesh": asset.obj_path, "R": cam.R_wc @ R_w, "t": cam.R_wc @ p + cam.t_wc,
                        "scale": scale, **{k: v for k, v in look.items() if k != "colour"}})  # fmt: skip
            meta.append({"object": asset.name, "target": is_target,
                         "prompt": prompt_for(asset.name, look.get("colour"), asset.vertices)})  # fmt: skip
        # Targets first, so their labels are 0..n-1 in the render.
        order = [i for i, m in enumerate(meta) if m["target"]] + [
            i for i, m in enumerate(meta) if not m["target"]
        ]
        obs, meta, world = [obs[i] for i in order], [meta[i] for i in order], [world[i] for i in order]
        n_tg = sum(m["target"] for m in meta)
        el, az = math.radians(rng.uniform(35, 80)), rng.uniform(0, 2 * math.pi)
        l_world = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        light = replace(random_light(rng), direction=tuple(float(v) for v in cam.R_wc @ l_world))
        rgb, labels = self.r.render(obs, cam.K, W, H, light)
        bg = tt.table_background(rng, cam, self.photos, half_side, hits)
        shadow = np.zeros((H, W), np.float32)
        for verts in world:
            sub = verts[:: max(1, len(verts) // 300)]
            shadow = np.maximum(shadow, tt.cast_shadow_mask(cam, sub, l_world))
        shadow = cv2.GaussianBlur(shadow, (0, 0), rng.uniform(1.5, 5))
        bg = bg * (1 - rng.uniform(0.25, 0.6) * shadow[..., None])
        img = np.where((labels >= 0)[..., None], rgb.astype(np.float32) / 255, bg)
        img = tt.apply_camera_model(rng, img)
        path = self.out / "scenes" / f"{task:04d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(path)
        lab = np.where(labels < 0, 0, np.where(labels < n_tg, labels + 1, labels - n_tg + 100))
        Image.fromarray(lab.astype(np.uint8)).save(path.with_name(f"{task:04d}_labels.png"))
        # Unoccluded pixels: each target alone, at half resolution (counts x 4).
        K2 = cam.K.copy()
        K2[:2] *= 0.5
        targets = []
        for i, m in enumerate(meta[:n_tg]):
            box = mask_box(labels == i)
            if box is None:
                continue
            _, alone = self.r.render([obs[i]], K2, W // 2, H // 2, light)
            full = max(int((alone == 0).sum()) * 4, 1)
            visible = int((labels == i).sum())
            targets.append({"object": m["object"], "prompt": m["prompt"], "bbox": box, "mask_value": i + 1,
                            "R": obs[i]["R"].tolist(), "t": obs[i]["t"].tolist(), "pixels": visible,
                            "occlusion": round(float(np.clip(1 - visible / full, 0, 1)), 3),
                            "object_px": round(max(box[2] - box[0], box[3] - box[1]), 1)})  # fmt: skip
        return {"id": f"scene-{task:04d}", "image": f"scenes/{task:04d}.png",
                "masks": f"scenes/{task:04d}_labels.png", "K": cam.K.tolist(), "targets": targets,
                "style": "tabletop", "objects": len(obs)}  # fmt: skip


def _table_spot(
    rng: np.random.Generator,
    cam,
    hits: np.ndarray,
    half_side: float,
    placed: dict,
    scale: float,
    front_of: int | None,
):
    """Where on the table (world ``(x, y)``) an object of ``scale`` goes, given the objects already
    ``placed`` (spec index -> (xy, scale)): in front of target ``front_of`` if given, else often
    beside another object, else anywhere in view; None after 60 tries."""
    W, H = cam.width, cam.height
    for _ in range(60):
        if front_of is not None:
            q, s = placed[front_of]
            towards = (cam.centre[:2] - q) / max(np.linalg.norm(cam.centre[:2] - q), 1e-9)
            side = np.array([-towards[1], towards[0]])
            xy = q + (scale + s) * (rng.uniform(0.35, 0.9) * towards + rng.uniform(-0.5, 0.5) * side)
        elif placed and rng.uniform() < 0.55:
            # Beside an object already there, on the camera's side of it more often than not:
            # clutter, contact and occlusion.
            q, s = list(placed.values())[int(rng.integers(len(placed)))]
            towards = cam.centre[:2] - q
            a = math.atan2(towards[1], towards[0]) + math.radians(rng.uniform(-100, 100))
            xy = q + rng.uniform(0.55, 1.1) * (scale + s) * np.array([math.cos(a), math.sin(a)])
        else:
            uv = rng.uniform([0.05 * W, 0.2 * H], [0.95 * W, 0.95 * H])
            xy = hits[min(int(uv[1]), H - 1), min(int(uv[0]), W - 1), :2]
        if not np.all(np.isfinite(xy)) or np.abs(xy).max() > 0.9 * half_side:
            continue
        uv = cam.project(np.array([[xy[0], xy[1], 0.0]]))[0]
        if not (0 <= uv[0] < W and 0 <= uv[1] < H):
            continue
        # Close enough to touch and hide each other, not so close that most of one is inside
        # another (an occluder may stand closer to its target).
        if all(np.linalg.norm(xy - q) > 0.5 * (scale + s) for m, (q, s) in placed.items() if m != front_of):
            return xy
    return None


_W: _Worker | None = None


def _init(out: str, cfg_d: dict, assets: dict) -> None:
    global _W
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _W = _Worker(Path(out), SynthConfig(**cfg_d), assets)


def _run(job: tuple[str, int]):
    kind, i = job
    assert _W is not None
    return kind, i, (_W.views(i) if kind == "views" else _W.scene(i))


def select_objects(cfg: SynthConfig, cache: Path) -> list[MeshAsset]:
    """``cfg.objects`` objects of the split, the same ones for the same seed.

    Test: every named mesh, then procedural ones in a seeded order. Train: a
    seeded order over all three kinds (procedural, named, composed primitives).
    """
    proc, named = object_split(cfg.split)
    rng = np.random.default_rng([cfg.seed, 0])
    if cfg.split == "test":
        pool = [("proc", int(i)) for i in rng.permutation(len(proc))]
        assets = named_meshes(named, cache)
    else:
        kinds = [("proc", i) for i in range(len(proc))] + [("named", n) for n in named]
        kinds += [("comp", i) for i in range(COMPOSED_TRAIN)]
        pool = [kinds[int(i)] for i in rng.permutation(len(kinds))]
        assets = []
    for kind, key in pool:
        if len(assets) >= cfg.objects:
            break
        if kind == "proc":
            assets += procedural_meshes([proc[key]], cache)
        elif kind == "named":
            assets += named_meshes([key], cache)
        else:
            assets += composed_meshes([key], cache)
    return assets[: cfg.objects]


def _view_pairs(views: list[dict], cfg: SynthConfig, rng: np.random.Generator) -> list[tuple[int, int]]:
    """``cfg.pairs_per_object`` ordered ``(ref, query)`` view indices. Without an angle limit, each
    pair is drawn independently (so repeats are possible, as always); with one, distinct pairs are
    drawn from those within ``cfg.max_angle_deg`` (fewer where fewer exist)."""
    if cfg.max_angle_deg is None:
        return [tuple(int(v) for v in rng.choice(len(views), 2, replace=False))
                for _ in range(cfg.pairs_per_object)]  # fmt: skip
    from dvmcli.eval.metrics import rotation_error_deg  # torch: only with an angle limit

    ok = [(i, j) for i in range(len(views)) for j in range(len(views))
          if i != j and rotation_error_deg(views[j]["R"], views[i]["R"]) <= cfg.max_angle_deg]  # fmt: skip
    pick = rng.permutation(len(ok))[: cfg.pairs_per_object]
    return [ok[int(n)] for n in pick]


def make_pairs(rows: list[dict], cfg: SynthConfig) -> tuple[list[dict], list[dict]]:
    """Pairs of views of one object, with the contract's fields and their truth."""
    by_obj: dict[str, list[dict]] = {}
    for r in rows:
        by_obj.setdefault(r["object"], []).append(r)
    pairs, gts = [], []
    for obj in sorted(by_obj):
        views = by_obj[obj]
        if len(views) < 2:
            continue
        rng = np.random.default_rng([cfg.seed, 3, sum(map(ord, obj))])
        for k, (i, j) in enumerate(_view_pairs(views, cfg, rng)):
            a, b = views[i], views[j]
            pid = f"{obj}-{k:02d}"
            R_r, R_q = np.asarray(a["R"]), np.asarray(b["R"])
            prompt = a.get("prompt") or obj
            pairs.append({
                "id": pid, "ref": a["image"], "query": b["image"], "prompt": prompt,
                "K": b["K"], "K_ref": a["K"], "bbox": b["bbox"], "ref_bbox": a["bbox"],
                "ref_rotation": a["R"], "ref_depth": float(a["t"][2]),
                "ref_mask": a["mask"], "query_mask": b["mask"], "object": obj,
            })  # fmt: skip
            gts.append({"id": pid, "R_delta": (R_q @ R_r.T).tolist(), "t_query": b["t"], "bbox": b["bbox"],
                        "object": obj})  # fmt: skip
    return pairs, gts


def make_scene_pairs(rows: list[dict], scenes: list[dict], cfg: SynthConfig, min_pixels: int = 200):
    """Detector pairs: a view of each scene target as the reference, the scene as the query.

    The query box (``bbox``) is the target's true box, for ``dvm eval --no-boxes``
    or ``--compare-boxes`` to drop; targets under ``min_pixels`` visible pixels are skipped.
    """
    by_obj: dict[str, list[dict]] = {}
    for r in rows:
        by_obj.setdefault(r["object"], []).append(r)
    pairs, gts = [], []
    for sc in scenes:
        rng = np.random.default_rng([cfg.seed, 5, int(sc["id"].rsplit("-", 1)[1])])
        for k, tg in enumerate(sc["targets"]):
            views = by_obj.get(tg["object"])
            least = min_pixels if sc.get("style", "studio") == "studio" else min_pixels // 2
            if not views or tg.get("pixels", least) < least or tg.get("occlusion", 0.0) > MAX_OCCLUSION:
                continue
            a = views[int(rng.integers(len(views)))]
            pid = f"{sc['id']}-t{k}"
            R_r, R_q = np.asarray(a["R"]), np.asarray(tg["R"])
            pairs.append({
                "id": pid, "ref": a["image"], "query": sc["image"], "prompt": tg["prompt"],
                "K": sc["K"], "K_ref": a["K"], "bbox": tg["bbox"], "ref_bbox": a["bbox"],
                "ref_rotation": a["R"], "ref_depth": float(a["t"][2]), "object": tg["object"],
            })  # fmt: skip
            gt = {"id": pid, "R_delta": (R_q @ R_r.T).tolist(), "t_query": tg["t"], "bbox": tg["bbox"],
                  "object": tg["object"]}  # fmt: skip
            if "occlusion" in tg:
                gt["occlusion"] = tg["occlusion"]
            gts.append(gt)
    return pairs, gts


def synthesise(out: Path, cfg: SynthConfig, progress=None) -> dict:
    """Render ``cfg`` into ``out``; returns the summary also written to meta.json.

    ``progress(n_done, n_total)`` is called as tasks finish.
    """
    import multiprocessing as mp

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cache = out / "assets"
    objects = select_objects(cfg, cache)
    textures = make_textures(cache / "textures", 64, seed=cfg.seed + 7)
    # Distractors come from the same split, so test scenes hold no training object.
    proc, _ = object_split(cfg.split)
    assets = {"objects": objects, "textures": textures, "distractors": procedural_meshes(proc[-40:], cache)}
    jobs = [("views", i) for i in range(len(objects))] + [("scenes", i) for i in range(cfg.scenes)]
    results: dict[tuple[str, int], object] = {}
    if cfg.workers > 1 and len(jobs) > 1:
        ctx = mp.get_context("spawn")
        with ctx.Pool(cfg.workers, _init, (str(out), asdict(cfg), assets)) as pool:
            for n, (kind, i, res) in enumerate(pool.imap_unordered(_run, jobs), 1):
                results[(kind, i)] = res
                if progress:
                    progress(n, len(jobs))
    else:
        _init(str(out), asdict(cfg), assets)
        for n, job in enumerate(jobs, 1):
            kind, i, res = _run(job)
            results[(kind, i)] = res
            if progress:
                progress(n, len(jobs))
    rows = [r for i in range(len(objects)) for r in results[("views", i)]]
    scenes = [results[("scenes", i)] for i in range(cfg.scenes)]
    pairs, gts = make_pairs(rows, cfg)

    def write(name, items):
        tmp = out / f".{name}.tmp"
        tmp.write_text("".join(json.dumps(x) + "\n" for x in items))
        tmp.replace(out / name)

    write("views.jsonl", rows)
    write("pairs.jsonl", pairs)
    write("gt.jsonl", gts)
    if cfg.scenes:
        write("scenes.jsonl", scenes)
        s_pairs, s_gts = make_scene_pairs(rows, scenes, cfg)
        write("scene_pairs.jsonl", s_pairs)
        write("scene_gt.jsonl", s_gts)
    wall = time.perf_counter() - t0
    n_img = len(rows) + len(scenes)
    meta = {
        "config": asdict(cfg), "objects": [a.name for a in objects], "views": len(rows),
        "pairs": len(pairs), "scenes": len(scenes), "wall_s": round(wall, 2),
        "images_per_s": round(n_img / wall, 1) if wall > 0 else None,
    }  # fmt: skip
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta
