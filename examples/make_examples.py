"""Render the bundled example pairs with pybullet's TinyRenderer.

    python examples/make_examples.py            # rewrites examples/<name>/ and examples/pairs.jsonl

Each pair shows one test-split object (never used for training) from two
orbit views 20-40 degrees apart, on a procedural background, at 320x240.
The mug, the duck and the soccerball carry printed photos (matplotlib's
sample portrait of Grace Hopper, scikit-image's gravel and its scanned page,
on the data engine's box UVs): the textured case, where feature matching can
work; the domino keeps its own plain look, the textureless case, where the
default answers the identity at confidence 0 and says so.
Writes per pair: ref.png, query.png, K.json (shared by both views), gt.json
(R_delta = R_q R_r^T, the query box and translation), and the pairs/gt files
in the CONTRACT format.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from dvmcli.synth.assets import named_meshes
from dvmcli.synth.dataset import (
    composite,
    make_backgrounds,
    mask_box,
    photo_sources,
    random_rotation,
    rot_x,
    rot_y,
)
from dvmcli.synth.render import Light, Renderer

HERE = Path(__file__).resolve().parent
W, H = 320, 240
# name, azimuth change (deg), printed photo (None: the mesh's own look)
OBJECTS = [("duck", 25.0, "gravel.png"), ("domino", 35.0, None), ("soccerball", 30.0, "page.png"),
           ("mug", 30.0, "grace_hopper.jpg")]  # fmt: skip


def main() -> None:
    rng = np.random.default_rng(2026)
    K = np.array([[300.0, 0, W / 2], [0, 300.0, H / 2], [0, 0, 1]])
    cache = Path(tempfile.mkdtemp(prefix="dvm-assets-"))
    r = Renderer()
    pairs, gts = [], []
    photos = {p.name: p for p in photo_sources()}
    for name, daz, photo in OBJECTS:
        asset = named_meshes([name], cache)[0]
        R0 = random_rotation(rng)
        el = np.deg2rad(rng.uniform(-20, 20))
        az = rng.uniform(0, 2 * np.pi)
        t = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), 4.0])
        bg = make_backgrounds(1, W, rng)[0][:H]
        light = Light(direction=(0.4, -0.8, -0.5), ambient=0.55, diffuse=0.6, specular=0.1)
        views = []
        for a in (az, az + np.deg2rad(daz)):
            R = rot_x(el) @ rot_y(a) @ R0
            if photo is not None:
                look = {"texture": photos[photo], "rgba": (1, 1, 1, 1)}
            else:
                look = {"texture": asset.texture} if asset.texture else {"rgba": (0.9, 0.3, 0.2, 1)}
            rgb, labels = r.render([{"mesh": asset.obj_path, "R": R, "t": t, **look}], K, W, H, light)
            views.append((R, composite(rgb, labels, bg), mask_box(labels == 0)))
        d = HERE / name
        d.mkdir(exist_ok=True)
        (R_r, ref, ref_box), (R_q, query, q_box) = views
        Image.fromarray(ref).save(d / "ref.png")
        Image.fromarray(query).save(d / "query.png")
        (d / "K.json").write_text(
            json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}) + "\n"
        )
        gt = {"id": name, "R_delta": (R_q @ R_r.T).tolist(), "t_query": t.tolist(), "bbox": q_box,
              "ref_bbox": ref_box, "ref_rotation": R_r.tolist()}  # fmt: skip
        (d / "gt.json").write_text(json.dumps(gt, indent=2) + "\n")
        pairs.append({"id": name, "ref": f"{name}/ref.png", "query": f"{name}/query.png",
                      "K": f"{name}/K.json",
                      "prompt": name, "bbox": q_box, "ref_bbox": ref_box, "ref_depth": 4.0})  # fmt: skip
        gts.append({k: gt[k] for k in ("id", "R_delta", "t_query", "bbox")})
    (HERE / "pairs.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))
    (HERE / "gt.jsonl").write_text("".join(json.dumps(g) + "\n" for g in gts))
    print(f"wrote {len(pairs)} pairs to {HERE}")


if __name__ == "__main__":
    main()
