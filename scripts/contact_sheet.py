"""A contact sheet of a `dvm synth` folder: the first views of the first objects, one row each.

python scripts/contact_sheet.py DATA_DIR OUT.png [--objects 8] [--views 6] [--tile 96]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--tile", type=int, default=96)
    args = ap.parse_args()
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
