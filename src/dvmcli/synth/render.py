"""Headless rendering with pybullet's TinyRenderer (CPU, no system GL needed).

The pybullet world frame is made the OpenCV camera frame (x right, y down,
z forward), so an object's base pose *is* its camera pose ``(R, t)``:
``x_cam = R x_obj + t``. The projection is built from ``K`` exactly, pixel
origin at the top-left corner of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Light", "Renderer", "gl_projection"]

# OpenGL eye coordinates are OpenCV's with y and z flipped.
_VIEW_CV = [1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, 1.0]


def gl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> list[float]:
    """The OpenGL projection (column-major, 16 floats) equivalent to pinhole ``K``."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.array(
        [
            [2 * fx / width, 0, 1 - 2 * cx / width, 0],
            [0, 2 * fy / height, 2 * cy / height - 1, 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0],
        ]
    )
    return P.T.reshape(-1).tolist()


@dataclass(frozen=True)
class Light:
    direction: tuple[float, float, float] = (0.3, -1.0, -0.6)  # towards the light, camera frame
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.5
    diffuse: float = 0.6
    specular: float = 0.1


class Renderer:
    """Keeps one pybullet client and one body per mesh alive; moves them per frame.

    Bodies not in a frame are parked behind the camera, outside the frustum.
    """

    PARK = (0.0, 0.0, -1000.0)

    def __init__(self) -> None:
        import pybullet as p

        self._p = p
        self.cid = p.connect(p.DIRECT)
        self._bodies: dict[str, int] = {}
        self._textures: dict[str, int] = {}

    def close(self) -> None:
        if self.cid is not None:
            self._p.disconnect(self.cid)
            self.cid = None

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    def body(self, obj_path: Path, scale: float = 1.0) -> int:
        key = f"{obj_path}@{scale:g}"
        if key not in self._bodies:
            p = self._p
            vis = p.createVisualShape(
                p.GEOM_MESH, fileName=str(obj_path), meshScale=[scale] * 3, physicsClientId=self.cid
            )
            if vis < 0:
                raise RuntimeError(f"pybullet could not load mesh {obj_path}")
            self._bodies[key] = p.createMultiBody(
                baseMass=0, baseVisualShapeIndex=vis, basePosition=self.PARK, physicsClientId=self.cid
            )
        return self._bodies[key]

    def texture(self, png: Path) -> int:
        key = str(png)
        if key not in self._textures:
            self._textures[key] = self._p.loadTexture(key, physicsClientId=self.cid)
        return self._textures[key]

    def render(
        self,
        objects: list[dict],
        K: np.ndarray,
        width: int,
        height: int,
        light: Light = Light(),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render objects, each ``{"mesh": Path, "R": (3,3), "t": (3,), "scale": float,
        "rgba": (4,), "texture": Path | None}`` (each scale used makes one more body,
        so vary an object's size through its depth instead). Returns ``(H, W, 3)`` uint8 RGB and
        ``(H, W)`` int32 instance labels (-1 background, i for objects[i])."""
        from scipy.spatial.transform import Rotation

        p = self._p
        ids = []
        for ob in objects:
            b = self.body(ob["mesh"], ob.get("scale", 1.0))
            q = Rotation.from_matrix(np.asarray(ob["R"], dtype=np.float64)).as_quat()  # xyzw
            p.resetBasePositionAndOrientation(
                b, list(map(float, ob["t"])), q.tolist(), physicsClientId=self.cid
            )
            kw = {"rgbaColor": list(ob.get("rgba", (1, 1, 1, 1)))}
            tex = ob.get("texture")
            kw["textureUniqueId"] = self.texture(tex) if tex is not None else -1
            p.changeVisualShape(b, -1, physicsClientId=self.cid, **kw)
            ids.append(b)
        zs = [float(ob["t"][2]) for ob in objects]
        near, far = max(0.01, min(zs) - 2.0), max(zs) + 2.0
        _, _, rgba, _, seg = p.getCameraImage(
            width, height, viewMatrix=_VIEW_CV, projectionMatrix=gl_projection(K, width, height, near, far),
            renderer=p.ER_TINY_RENDERER, shadow=0, lightDirection=list(light.direction),
            lightColor=list(light.colour), lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse, lightSpecularCoeff=light.specular,
            physicsClientId=self.cid,
        )  # fmt: skip
        for b in ids:
            p.resetBasePositionAndOrientation(b, self.PARK, [0, 0, 0, 1], physicsClientId=self.cid)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
        seg = np.asarray(seg, dtype=np.int64).reshape(height, width)
        labels = np.full((height, width), -1, dtype=np.int32)
        for i, b in enumerate(ids):
            labels[(seg & ((1 << 24) - 1)) == b] = i
        return rgb, labels
