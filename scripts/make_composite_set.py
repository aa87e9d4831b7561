"""Build a real-appearance detector set: real objects cut out of photos, pasted into cluttered photos.

    python scripts/make_composite_set.py ../shared/validation/temple OUT [--seed 0] [--min-px 20 --max-px 150]

For each pair of a pairs file with query boxes, the query's object is cut out
(``--cut``): ``threshold``, the pixels brighter than ``--threshold`` inside its
box (temple: a plaster model on black cloth); ``masks``, the set's own
``masks/IMAGE.png`` (ethiopian-head); ``pair-masks``, the query's mask that `dvm
synth` writes beside each view (``--masks`` is the same); ``grabcut``, OpenCV's
GrabCut seeded by the box (bottle01: an object on a carpet); ``auto``, ``masks``
where the set has a ``masks/`` folder, else ``threshold`` where its name says
temple, else ``grabcut``. The cut-out is scaled so that its longer
side is ``--min-px`` to ``--max-px``, and pasted onto a 640x480 crop of a photo
that ships in an installed wheel (scikit-image's and matplotlib's sample
photos, blurred, recoloured), among distractors: patches of the other photos,
some tinted to the object's mean colour, some in front of it. The reference is
the original photo, unseen by the compositing. The query's intrinsics follow
the scale and the shift, so the ground-truth rotation stays exact.

Writes ``OUT/images/*.png``, ``OUT/pairs.jsonl`` (with the true query box, which
``dvm eval --no-boxes`` drops) and ``OUT/gt.jsonl`` (``R_delta``, ``bbox``, and
``occlusion``: the share of the object's pixels the distractors cover). Keep it
local: it is made of the validation photos.

    dvm eval --pairs OUT/pairs.jsonl --gt OUT/gt.jsonl --no-boxes --features xfeat -o report.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from dvmcli.io.images import load_image
from dvmcli.io.intrinsics import parse_K
from dvmcli.io.pairs import read_pairs
from dvmcli.synth.dataset import photo_sources

W, H = 640, 480


def cut_out(image: np.ndarray, box, threshold: float) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """The object's pixels inside ``box``: ``(crop (h, w, 3), mask (h, w) bool, (x0, y0))``."""
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    x0, y0 = max(x0, 0), max(y0, 0)
    crop = image[y0:y1, x0:x1]
    grey = crop.astype(np.float32).mean(2) / 255.0
    mask = grey > threshold
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8)) > 0
    return crop, mask, (x0, y0)


def grabcut(image: np.ndarray, box, iterations: int = 5) -> np.ndarray:
    """``(H, W)`` bool: GrabCut's foreground seeded by ``box`` (outside it: background), the
    largest connected part kept, holes closed."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    mask = np.zeros((h, w), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(cv2.cvtColor(image, cv2.COLOR_RGB2BGR), mask, (x0, y0, x1 - x0, y1 - y0), bgd, fgd,
                iterations, cv2.GC_INIT_WITH_RECT)  # fmt: skip
    fg = np.isin(mask, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n > 1:
        fg = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    return cv2.morphologyEx(fg, cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8)) > 0


def background(rng: np.random.Generator, photos: list[np.ndarray]) -> np.ndarray:
    """A 640x480 view of a random photo: resized to cover, cropped, blurred, colour-shifted."""
    p = photos[int(rng.integers(len(photos)))]
    s = max(W / p.shape[1], H / p.shape[0]) * rng.uniform(1.0, 1.6)
    big = cv2.resize(p, (int(np.ceil(p.shape[1] * s)), int(np.ceil(p.shape[0] * s))))
    x, y = int(rng.integers(big.shape[1] - W + 1)), int(rng.integers(big.shape[0] - H + 1))
    out = big[y : y + H, x : x + W].astype(np.float32)
    out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 2.5))
    out = out * rng.uniform(0.7, 1.2, size=3) + rng.uniform(-20, 20)
    return np.clip(out, 0, 255).astype(np.uint8)


def blob(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random smooth blob mask ``(h, w)`` bool."""
    noise = cv2.GaussianBlur(rng.uniform(size=(h, w)).astype(np.float32), (0, 0), max(h, w) / 6)
    yy, xx = np.mgrid[:h, :w]
    r = ((yy - h / 2) / (h / 2)) ** 2 + ((xx - w / 2) / (w / 2)) ** 2
    return (noise - noise.mean()) / (noise.std() + 1e-6) * 0.3 + (1 - r) > 0.3


def paste(canvas: np.ndarray, patch: np.ndarray, mask: np.ndarray, x: int, y: int) -> np.ndarray:
    """Paste ``patch`` where ``mask`` is set at ``(x, y)``, clipped to the canvas; returns the
    canvas pixels it covered."""
    h, w = mask.shape
    cx0, cy0, cx1, cy1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
    full = np.zeros((H, W), bool)
    if cx1 <= cx0 or cy1 <= cy0:
        return full
    m = mask[cy0 - y : cy1 - y, cx0 - x : cx1 - x]
    region = canvas[cy0:cy1, cx0:cx1]
    region[m] = patch[cy0 - y : cy1 - y, cx0 - x : cx1 - x][m]
    full[cy0:cy1, cx0:cx1] = m
    return full


def distractor(
    rng: np.random.Generator, photos: list[np.ndarray], side: int, tint
) -> tuple[np.ndarray, np.ndarray]:
    """A patch of a photo in a blob mask, ``side`` px, tinted to ``tint`` (RGB) half the time."""
    p = photos[int(rng.integers(len(photos)))]
    h = w = max(8, side)
    s = max(h / p.shape[0], w / p.shape[1]) * rng.uniform(1, 3)
    big = cv2.resize(p, (max(w, int(p.shape[1] * s)), max(h, int(p.shape[0] * s))))
    y, x = int(rng.integers(big.shape[0] - h + 1)), int(rng.integers(big.shape[1] - w + 1))
    patch = big[y : y + h, x : x + w].astype(np.float32)
    if rng.uniform() < 0.5:  # share the target's colour
        patch = patch / (patch.mean((0, 1)) + 1) * np.asarray(tint, np.float32)
    return np.clip(patch, 0, 255).astype(np.uint8), blob(rng, h, w)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "source", type=Path, help="a folder with pairs.jsonl and gt.jsonl whose query boxes are given"
    )
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-px", type=int, default=20)
    ap.add_argument("--max-px", type=int, default=150)
    ap.add_argument("--threshold", type=float, default=0.19, help="object pixels: brighter than this (0-1)")
    ap.add_argument(
        "--cut",
        choices=("auto", "threshold", "masks", "pair-masks", "grabcut"),
        default="auto",
        help="how the object is cut out of the query (see above)",
    )
    ap.add_argument("--masks", action="store_true", help="the same as --cut pair-masks")
    ap.add_argument("--distractors", type=int, nargs=2, default=(4, 12), metavar=("MIN", "MAX"))
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    photos = [load_image(p) for p in photo_sources()]
    if not photos:
        raise SystemExit("no sample photos found (install scikit-image or matplotlib)")
    gts = {
        json.loads(x)["id"]: json.loads(x) for x in (args.source / "gt.jsonl").read_text().splitlines() if x
    }
    (args.out / "images").mkdir(parents=True, exist_ok=True)
    cut = "pair-masks" if args.masks else args.cut
    if cut == "auto":
        has_masks = (args.source / "masks").is_dir()
        cut = "masks" if has_masks else "threshold" if "temple" in args.source.name else "grabcut"
    masks = {}
    if cut == "pair-masks":
        for line in (args.source / "pairs.jsonl").read_text().splitlines():
            if line.strip():
                d = json.loads(line)
                if d.get("query_mask"):
                    masks[d["id"]] = args.source / d["query_mask"]
    pairs, gt_out = [], []
    for _, spec, _ in read_pairs(args.source / "pairs.jsonl"):
        if isinstance(spec, Exception) or spec.bbox is None or (cut == "pair-masks" and spec.id not in masks):
            continue
        q = load_image(spec.query)
        crop, mask, (bx, by) = cut_out(q, spec.bbox, args.threshold)
        if cut in ("masks", "pair-masks"):
            own = args.source / "masks" / f"{Path(spec.query).stem}.png"
            path = masks[spec.id] if cut == "pair-masks" else own
            full = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if full is None:
                raise SystemExit(f"cannot read the query mask {path} of pair {spec.id}")
            mask = full[by : by + crop.shape[0], bx : bx + crop.shape[1]] > 127
        elif cut == "grabcut":
            mask = grabcut(q, spec.bbox)[by : by + crop.shape[0], bx : bx + crop.shape[1]]
        ys, xs = np.nonzero(mask)
        if len(xs) < 50:
            continue
        # Tight to the object's pixels, then scaled so its longer side is min-px..max-px.
        tx0, ty0, tx1, ty1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
        crop, mask = crop[ty0:ty1, tx0:tx1], mask[ty0:ty1, tx0:tx1]
        side = float(np.exp(rng.uniform(np.log(args.min_px), np.log(args.max_px))))
        s = side / max(crop.shape[:2])
        w, h = max(2, int(round(crop.shape[1] * s))), max(2, int(round(crop.shape[0] * s)))
        obj = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        px, py = int(rng.integers(0, W - w + 1)), int(rng.integers(0, H - h + 1))
        canvas = background(rng, photos)
        tint = obj[m].mean(0)
        n_d = int(rng.integers(args.distractors[0], args.distractors[1] + 1))
        n_front = int(rng.integers(0, 3))  # in front of the object: occluders
        for _ in range(n_d - n_front):
            d_side = int(side * rng.uniform(0.6, 1.6))
            patch, dm = distractor(rng, photos, d_side, tint)
            paste(canvas, patch, dm, int(rng.integers(-d_side // 2, W)), int(rng.integers(-d_side // 2, H)))
        visible = paste(canvas, obj, m, px, py)
        full = int(visible.sum())
        for _ in range(n_front):
            d_side = int(side * rng.uniform(0.3, 0.8))
            patch, dm = distractor(rng, photos, d_side, tint)
            ox = px + int(rng.integers(-d_side // 2, w - d_side // 2 + 1))
            oy = py + int(rng.integers(-d_side // 2, h - d_side // 2 + 1))
            visible &= ~paste(canvas, patch, dm, ox, oy)
        occlusion = 1.0 - float(visible.sum()) / max(full, 1)
        # u' = s (u - (bx + tx0)) + px: the query's intrinsics become A K.
        ox, oy = bx + tx0, by + ty0
        A = np.array([[s, 0, px - s * ox], [0, s, py - s * oy], [0, 0, 1.0]])
        K = A @ parse_K(spec.K, what="K")
        name = f"{spec.id}.png"
        cv2.imwrite(str(args.out / "images" / name), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
        box = [float(px), float(py), float(px + w), float(py + h)]
        pairs.append({"id": spec.id, "ref": str(Path(spec.ref).resolve()), "query": f"images/{name}",
                      "K": K.tolist(), "K_ref": np.asarray(spec.K_ref).tolist(), "prompt": spec.prompt,
                      "ref_bbox": None if spec.ref_bbox is None else list(spec.ref_bbox),
                      "bbox": box})  # fmt: skip
        gt_out.append({"id": spec.id, "R_delta": gts[spec.id]["R_delta"], "bbox": box,
                       "occlusion": round(occlusion, 4), "object_px": round(side, 1)})  # fmt: skip
    (args.out / "pairs.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))
    (args.out / "gt.jsonl").write_text("".join(json.dumps(g) + "\n" for g in gt_out))
    print(f"{len(pairs)} composite pairs ({cut} cut-outs) -> {args.out}")


if __name__ == "__main__":
    main()
