"""A contact sheet of a `dvm synth` folder: the first views of the first objects, one row each;
or, with ``--scenes N``, its first N detector scenes with each target's true box drawn (green,
its occlusion written beside it).

python scripts/contact_sheet.py DATA_DIR OUT.png [--objects 8] [--views 6] [--tile 96]
python scripts/contact_sheet.py DATA_DIR OUT.png --scenes 6 [--columns 3] [--tile 320]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image


def scene_sheet(args) -> None:
    import cv2

    scenes = [json.loads(x) for x in (args.data / "scenes.jsonl").read_text().splitlines()][: args.scenes]
    tw = args.tile or 320
    tiles = []
    for sc in scenes:
        img = np.asarray(Image.open(args.data / sc["image"]).convert("RGB")).copy()
        s = tw / img.shape[1]
        img = cv2.resize(img, (tw, round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        for t in sc["targets"]:
            x0, y0, x1, y1 = (int(round(v * s)) for v in t["bbox"])
            cv2.rectangle(img, (x0, y0), (x1, y1), (0, 255, 0), 1)
            if "occlusion" in t:
                cv2.putText(img, f"{t['occlusion']:.0%}", (x0, max(y0 - 2, 8)), cv2.FONT_HERSHEY_SIMPLEX,
                            0.3, (0, 255, 0), 1, cv2.LINE_AA)  # fmt: skip
        tiles.append(img)
    h = max(t.shape[0] for t in tiles)
    cols = args.columns
    rows = [tiles[i : i + cols] for i in range(0, len(tiles), cols)]
    sheet = np.zeros((h * len(rows), tw * cols, 3), np.uint8)
    for r, row in enumerate(rows):
        for c, t in enumerate(row):
            sheet[r * h : r * h + t.shape[0], c * tw : (c + 1) * tw] = t
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(args.out, optimize=True)
    print(f"{len(tiles)} scenes -> {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--tile", type=int, default=None, help="tile width, px (96 for views, 320 for scenes)")
    ap.add_argument("--scenes", type=int, default=0, help="show this many scenes instead of views")
    ap.add_argument("--columns", type=int, default=3)
    args = ap.parse_args()
    if args.scenes:
        scene_sheet(args)
        return
    args.tile = args.tile or 96
    rows: dict[str, list[str]] = {}
    for line in (args.data / "views.jsonl").read_text().splitlines():
        v = json.loads(line)
        rows.setdefault(v["object"], []).append(v["image"])
    objs = list(rows)[: args.objects]
    t = args.tile
    sheet = np.zeros((t * len(objs), t * args.views, 3), np.uint8)
    for i, o in enumerate(objs):
        for j, rel in enumerate(rows[o][: args.views]):
            img = Image.open(args.data / rel).convert("RGB").resize((t, t), Image.BILINEAR)
            sheet[i * t : (i + 1) * t, j * t : (j + 1) * t] = np.asarray(img)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(args.out, optimize=True)
    print(f"{len(objs)} objects x {args.views} views -> {args.out}")


if __name__ == "__main__":
    main()
