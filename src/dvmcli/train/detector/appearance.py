"""The appearance head: cell embeddings trained contrastively (InfoNCE) across scene pairs."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from dvmcli.detect.maps import STRIDE, head_inputs
from dvmcli.train.detector.common import _letterbox, _one_cycle, _rgb, _scene_pairs


def _cells(mask: np.ndarray, g: int) -> np.ndarray:
    """The share of each of ``g x g`` cells that ``mask`` covers."""
    return cv2.resize(mask, (g, g), interpolation=cv2.INTER_AREA)


@torch.inference_mode()
def appearance_pairs(folder: Path, inputs: torch.Tensor, cache_offset: int, size: int = 320,
                     limit: int | None = None, progress=None) -> list[dict]:  # fmt: skip
    """Training items of the appearance head from one folder's scene pairs.

    ``inputs``: the cached head inputs (:func:`cache_scene_inputs`) whose full view of
    scene ``i`` of this folder is ``cache_offset + 2 * i``. Each item holds the
    cells (inputs, true-mask weights) of the reference crop, at the REF_SIZES
    scale nearest the target's size, and of every object of the scene, and the
    target's place among those objects.
    """
    from dvmcli.crop import crop_square
    from dvmcli.detect.reference import REF_SIZES
    from dvmcli.features import get_extractor

    ext = get_extractor("xfeat")
    folder = Path(folder)
    rows = _scene_pairs(folder)
    rows = rows[:limit] if limit else rows
    scenes: dict[str, tuple[list, list[int], float]] = {}
    items = []
    g = size // STRIDE
    for n, r in enumerate(rows, 1):
        sid, k = r["id"].rsplit("-t", 1)
        if sid not in scenes:
            lab = np.asarray(Image.open(folder / r["query"].replace(".png", "_labels.png")))
            lab, sx = _letterbox(lab, size, nearest=True)  # as cache_scene_inputs made the full view
            vals = [int(v) for v in np.unique(lab) if v > 0]
            x = inputs[cache_offset + 2 * int(sid.rsplit("-", 1)[1])].flatten(1).T  # (g*g, C)
            objs = []
            for v in vals:
                w = torch.from_numpy(_cells((lab == v).astype(np.float32), g)).flatten()
                keep = w > 0.05
                objs.append((x[keep].clone(), w[keep]))
            scenes[sid] = (objs, vals, sx)
        objs, vals, sx = scenes[sid]
        if int(k) + 1 not in vals:
            continue
        b = r["bbox"]
        side = max(b[2] - b[0], b[3] - b[1]) * sx
        s = min(REF_SIZES, key=lambda z: abs(np.log(side / (z / 1.15))))
        ref = _rgb(folder / r["ref"])
        mask = np.asarray(Image.open(folder / r["ref"].replace(".png", "_mask.png"))).astype(np.float32) / 255
        crop = crop_square(ref, r["ref_bbox"], s, 1.15)[0]
        mcrop = crop_square(mask, r["ref_bbox"], s, 1.15)[0]
        xr = head_inputs(ext, torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 255)[0]
        wr = torch.from_numpy(_cells(mcrop.astype(np.float32), s // STRIDE)).flatten()
        keep = wr > 0.05
        items.append({"ref": (xr.flatten(1).T[keep].half(), wr[keep]), "objects": objs,
                      "target": vals.index(int(k) + 1)})  # fmt: skip
        if progress:
            progress(n, len(rows))
    return items


def _subsample(c: torch.Tensor, w: torch.Tensor, k: int, rng: np.random.Generator):
    if len(c) <= k:
        return c, w
    step = len(c) // k
    start = int(rng.integers(step))  # every step-th cell from a random start: spread over the object
    return c[start::step][:k], w[start::step][:k]


def _pooled(app, groups: list[tuple[torch.Tensor, torch.Tensor]], max_cells: int | None = None,
            rng: np.random.Generator | None = None) -> torch.Tensor:  # fmt: skip
    """Unit weighted-mean embeddings ``(G, D)`` of groups of cells ``[(cells (n, C), weights (n,))]``.

    ``max_cells``: a random subset of at most this many cells per group (training speed).
    """
    if max_cells is not None and rng is not None:
        groups = [_subsample(c, w, max_cells, rng) for c, w in groups]
    x = torch.cat([c for c, _ in groups]).float()
    w = torch.cat([wt for _, wt in groups]).float()
    seg = torch.cat([torch.full((len(c),), i, dtype=torch.long) for i, (c, _) in enumerate(groups)])
    e = app.cells(x) * w[:, None]
    out = torch.zeros(len(groups), e.shape[1]).index_add_(0, seg, e)
    return F.normalize(out, dim=-1)


def train_appearance(items: list[dict], steps: int, batch: int = 32, lr: float = 2e-3, tau: float = 0.1,
                     seed: int = 0, val_share: float = 0.05, progress=None,
                     time_budget_s: float | None = None, max_cells: int = 48):  # fmt: skip
    """Fit an AppearanceHead: InfoNCE of each reference against every object of the batch's scenes.

    Returns the head and a log whose ``val`` holds the held-out top-1 of the target
    among the objects of its own scene.
    """
    from dvmcli.detect.heads import AppearanceHead

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    app = AppearanceHead()
    perm = rng.permutation(len(items))
    n_val = max(1, int(len(items) * val_share))
    val, tr = [items[i] for i in perm[:n_val]], [items[i] for i in perm[n_val:]]
    opt, sched = _one_cycle(app, lr, steps)
    log: dict = {"train": [], "val": []}
    t0 = time.perf_counter()

    def embed(chunk, sub=None):
        refs = _pooled(app, [it["ref"] for it in chunk], sub, rng)
        groups, starts = [], []
        for it in chunk:
            starts.append(len(groups))
            groups.extend(it["objects"])
        return refs, _pooled(app, groups, sub, rng), starts

    def evaluate():
        app.eval()
        hits = []
        with torch.no_grad():
            for i in range(0, len(val), 64):
                chunk = val[i : i + 64]
                refs, objs, starts = embed(chunk)
                for r, it, a in zip(refs, chunk, starts, strict=True):
                    hits.append(int((objs[a : a + len(it["objects"])] @ r).argmax()) == it["target"])
        app.train()
        return float(np.mean(hits))

    done = 0
    for step in range(steps):
        chunk = [tr[i] for i in rng.choice(len(tr), min(batch, len(tr)), replace=False)]
        refs, objs, starts = embed(chunk, max_cells)
        target = torch.tensor([a + it["target"] for a, it in zip(starts, chunk, strict=True)])
        loss = F.cross_entropy(refs @ objs.T / tau, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        done = step + 1
        if step % 50 == 0:
            log["train"].append({"step": step, "loss": float(loss.detach())})
        if (step + 1) % 250 == 0 or step + 1 == steps:
            log["val"].append({"step": step + 1, "top1": evaluate(), "wall_s": time.perf_counter() - t0})
        if progress:
            progress(step + 1, steps)
        if time_budget_s and time.perf_counter() - t0 > time_budget_s:
            log["val"].append({"step": step + 1, "top1": evaluate(), "wall_s": time.perf_counter() - t0})
            break
    app.eval()
    log["steps"], log["wall_s"] = done, time.perf_counter() - t0
    return app, log
