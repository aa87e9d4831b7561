"""Tabletop scenes that look like photos: a table plane seen by a tilted camera, objects resting on
it, their shadows, and a camera model (exposure, white balance, vignetting, blur, noise, JPEG).

Frames: the world has the table at ``z = 0``, ``z`` up; ``R_wc, t_wc`` map world points into the
OpenCV camera frame (x right, y down, z forward): ``x_cam = R_wc x_world + t_wc``. Images are
``(H, W, 3)``; float images are RGB in [0, 1]. Pixel origin: the top-left corner of the top-left pixel.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

__all__ = [
    "TableCamera",
    "apply_camera_model",
    "cast_shadow_mask",
    "rest_on_table",
    "table_background",
    "table_camera",
    "table_texture",
]


@dataclass(frozen=True)
class TableCamera:
    """A camera looking down at the table."""

    K: np.ndarray  # (3, 3) pinhole intrinsics, px
    R_wc: np.ndarray  # (3, 3) world -> camera rotation
    t_wc: np.ndarray  # (3,) world -> camera translation
    width: int  # image width, px
    height: int  # image height, px

    @property
    def centre(self) -> np.ndarray:
        """The camera centre in the world, ``(3,)``."""
        return -self.R_wc.T @ self.t_wc

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` -> pixels ``(N, 2)`` (points behind the camera are not handled)."""
        xc = X @ self.R_wc.T + self.t_wc
        uv = xc @ self.K.T
        return uv[:, :2] / uv[:, 2:3]

    def rays(self) -> np.ndarray:
        """The world direction of every pixel centre's ray, ``(H, W, 3)`` (not normalised)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        pix = np.stack([u, v, np.ones_like(u)], -1)
        return pix @ np.linalg.inv(self.K).T @ self.R_wc  # R_wc^T applied on the right = R_cw d

    def table_hits(self) -> np.ndarray:
        """Where each pixel's ray meets the table plane, ``(H, W, 3)`` (NaN where it does not)."""
        d = self.rays()
        C = self.centre
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -C[2] / d[..., 2]
        lam = np.where(lam > 0, lam, np.nan)
        return C + lam[..., None] * d


def table_camera(rng: np.random.Generator, width: int, height: int, object_px: float) -> TableCamera:
    """A camera 25-70 deg above the table, any azimuth, a few degrees of roll, focal length 0.8-1.3
    image widths, as far from the table's origin as puts a radius-1 object there ``object_px`` wide."""
    f = width * rng.uniform(0.8, 1.3)
    distance = 2 * f / object_px
    c = np.array([width / 2, height / 2]) + rng.normal(0, width * 0.01, 2)
    K = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    elev, azim = math.radians(rng.uniform(25, 70)), rng.uniform(0, 2 * math.pi)
    C = distance * np.array(
        [math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)]
    )
    # Look a little off the origin, so the table's origin is not always the image centre.
    target = np.array([*rng.normal(0, 0.1 * distance, 2), 0.0])
    fwd = (target - C) / np.linalg.norm(target - C)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    roll = math.radians(rng.normal(0, 3))
    Rz = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
    R_wc = Rz @ R
    return TableCamera(K=K, R_wc=R_wc, t_wc=-R_wc @ C, width=width, height=height)


def _wood(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size] / size
    warp = cv2.resize(
        rng.normal(0, 1, (8, 8)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC
    )
    rings = np.sin((yy * rng.uniform(20, 60) + warp * rng.uniform(0.5, 2.0)) * 2 * np.pi) * 0.5 + 0.5
    fibre = cv2.resize(rng.normal(0, 1, (size, 8)).astype(np.float32), (size, size)) * 0.15
    t = np.clip(rings * 0.7 + fibre + 0.15, 0, 1)
    light = np.array([0.72, 0.52, 0.32]) * rng.uniform(0.7, 1.2)
    dark = light * rng.uniform(0.45, 0.7)
    return dark + (light - dark) * t[..., None]


def _cloth(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    period = rng.uniform(3, 8)
    weave = (np.sin(xx / period * np.pi) * np.sin(yy / period * np.pi)) * 0.5 + 0.5
    base = rng.uniform(0.15, 0.9, 3)
    img = base * (0.8 + 0.2 * weave[..., None])
    if rng.uniform() < 0.4:  # checks or stripes
        band = rng.uniform(16, 64)
        stripes = ((xx // band + (yy // band) * rng.integers(0, 2)) % 2)[..., None]
        img = img * (1 - stripes) + rng.uniform(0.1, 0.9, 3) * (0.8 + 0.2 * weave[..., None]) * stripes
    return img


def _paper(rng: np.random.Generator, size: int) -> np.ndarray:
    base = rng.uniform(0.75, 0.97) * np.array([1.0, rng.uniform(0.95, 1.0), rng.uniform(0.85, 1.0)])
    grain = cv2.GaussianBlur(rng.normal(0, 0.03, (size, size)).astype(np.float32), (0, 0), 1.2)
    return base + grain[..., None]


def _photo_tile(rng: np.random.Generator, photo: Path, size: int) -> np.ndarray:
    img = np.asarray(Image.open(photo).convert("RGB"), dtype=np.float32) / 255
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.3, 0.8))
    y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
    tile = cv2.resize(img[y : y + side, x : x + side], (size // 2, size // 2), interpolation=cv2.INTER_AREA)
    # Mirrored 2x2 tiling: seamless, and a photo's structure at a table's scale.
    top = np.concatenate([tile, tile[:, ::-1]], 1)
    return np.concatenate([top, top[::-1]], 0)


def _recolour(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """A random hue turn, saturation and brightness change."""
    hsv = cv2.cvtColor(np.clip(img, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(0, 360)) % 360 if rng.uniform() < 0.5 else hsv[..., 0]
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.5, 1.3), 0, 1)
    hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(0.7, 1.2), 0, 1)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def table_texture(rng: np.random.Generator, photos: list[Path], size: int = 1024) -> tuple[np.ndarray, str]:
    """A table surface ``(size, size, 3)`` float and its kind: a tiled sample photo, wood, cloth or
    paper, recoloured and sometimes blurred."""
    kinds = ["wood", "cloth", "paper"] + (["photo", "photo"] if photos else [])
    kind = kinds[int(rng.integers(len(kinds)))]
    if kind == "wood":
        img = _wood(rng, size)
    elif kind == "cloth":
        img = _cloth(rng, size)
    elif kind == "paper":
        img = _paper(rng, size)
    else:
        img = _photo_tile(rng, photos[int(rng.integers(len(photos)))], size)
    img = _recolour(rng, img)
    if rng.uniform() < 0.3:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(1, 4))
    return np.clip(img, 0, 1).astype(np.float32), kind


def table_background(rng: np.random.Generator, cam: TableCamera, photos: list[Path], half_side: float,
                     hits: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """The empty scene, ``(H, W, 3)`` float: a table of ``2 half_side`` world units under the objects
    (its texture mapped through the plane's exact perspective), and past its edge or above the
    horizon a blurred photo. ``hits``: ``cam.table_hits()``, if the caller has it."""
    tex, _ = table_texture(rng, photos)
    T = tex.shape[0]
    hits = cam.table_hits() if hits is None else hits
    on_table = (
        np.isfinite(hits[..., 0]) & (np.abs(hits[..., 0]) < half_side) & (np.abs(hits[..., 1]) < half_side)
    )
    # World (x, y) -> texture pixel, through the texture repeated (mirrored) as often as needed.
    reps = rng.uniform(1.0, 3.0)
    mx = np.nan_to_num((hits[..., 0] / half_side + 1) / 2 * reps * T).astype(np.float32)
    my = np.nan_to_num((hits[..., 1] / half_side + 1) / 2 * reps * T).astype(np.float32)
    table = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    wall = table_texture(rng, photos, 512)[0] if photos else _paper(rng, 512).astype(np.float32)
    wall = cv2.resize(wall, (cam.width, cam.height))
    wall = cv2.GaussianBlur(wall, (0, 0), rng.uniform(2, 8)) * rng.uniform(0.5, 1.0)
    # Light falls off across the table: a gentle gradient, brighter near one side.
    g = np.linspace(rng.uniform(0.75, 1.0), rng.uniform(0.9, 1.1), cam.height, dtype=np.float32)[
        :, None, None
    ]
    out = np.where(on_table[..., None], table * g, wall)
    return np.clip(out, 0, 1).astype(np.float32)


def rest_on_table(vertices: np.ndarray, R_world: np.ndarray, scale: float, xy) -> np.ndarray:
    """The world position ``(3,)`` of an object's origin so that its mesh (``vertices`` ``(N, 3)``,
    object frame, turned by ``R_world`` and scaled) touches the table at ``xy`` from above."""
    z = (vertices @ R_world.T)[:, 2] * scale
    return np.array([float(xy[0]), float(xy[1]), float(-z.min())])


def cast_shadow_mask(cam: TableCamera, world_vertices: np.ndarray, light_dir: np.ndarray) -> np.ndarray:
    """The shadow an object casts on the table along ``light_dir`` (world, towards the light, z > 0):
    its vertices ``(N, 3)`` pushed down the light onto ``z = 0``, their hull filled, ``(H, W)`` float."""
    v = world_vertices
    onto = v - (v[:, 2:3] / max(light_dir[2], 0.2)) * light_dir[None]
    uv = cam.project(onto)
    mask = np.zeros((cam.height, cam.width), np.float32)
    if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
        return mask
    hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
    cv2.fillConvexPoly(mask, hull, 1.0, lineType=cv2.LINE_AA)
    return mask


def apply_camera_model(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """What a phone or webcam does to a scene: exposure and white-balance error, vignetting,
    defocus or motion blur, shot and read noise, then JPEG. ``(H, W, 3)`` float in [0, 1] ->
    uint8."""
    H, W = img.shape[:2]
    out = img * 2.0 ** rng.uniform(-0.7, 0.4)
    out = out * rng.uniform(0.85, 1.15, 3)[None, None]
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    out = out * (1 - rng.uniform(0, 0.45) * r2)[..., None]
    out = out.astype(np.float32)
    u = rng.uniform()
    if u < 0.3:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 1.8))
    elif u < 0.5:
        n = int(rng.integers(3, 10))
        k = np.zeros((n, n), np.float32)
        k[n // 2] = 1.0
        M = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), rng.uniform(0, 180), 1.0)
        k = cv2.warpAffine(k, M, (n, n))
        out = cv2.filter2D(out, -1, k / max(k.sum(), 1e-6))
    out = np.clip(out, 0, 1)
    shot, read = rng.uniform(0.0, 0.01), rng.uniform(0.002, 0.02)
    out = out + rng.normal(0, 1, out.shape).astype(np.float32) * np.sqrt(shot * out + read**2)
    # A display gamma tweak: cameras' tone curves differ.
    out = np.clip(out, 0, 1) ** rng.uniform(0.85, 1.15)
    u8 = (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)
    if rng.uniform() < 0.8:
        buf = io.BytesIO()
        Image.fromarray(u8).save(buf, format="JPEG", quality=int(rng.integers(35, 95)))
        u8 = np.asarray(Image.open(buf).convert("RGB"))
    return u8
