"""The target head: reads the reference's correlation with each cell and predicts its box."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from dvmcli.detect.heads import TargetHead
from dvmcli.detect.lite import LiteDetector
from dvmcli.detect.maps import STRIDE, best_descriptor_map, colour_backprojection, target_inputs
from dvmcli.train.detector.common import _fit_head, _letterbox, _one_cycle, _rgb, _scene_pairs
from dvmcli.train.detector.proposals import centernet_targets, head_loss


@torch.inference_mode()
def target_pairs(det: LiteDetector, folder: Path, inputs: torch.Tensor, cache_offset: int, size: int = 320,
                 limit: int | None = None, progress=None) -> list[dict]:  # fmt: skip
    """Training items of the target head from one folder's scene pairs.

    ``det``: a detector with its proposal and appearance heads (they stay frozen);
    ``inputs``: the cached head inputs whose full view of scene ``i`` is
    ``cache_offset + 2 * i`` (:func:`cache_scene_inputs`). Each item holds that index,
    the reference's pooled embedding ``(D,)``, its best-descriptor and colour maps
    ``(1, h, w)`` over the scene, and CenterNet targets of the target object alone.
    """
    folder = Path(folder)
    rows = _scene_pairs(folder)
    rows = rows[:limit] if limit else rows
    g = size // STRIDE
    cur_sid, items = None, []
    for n, r in enumerate(rows, 1):
        sid, k = r["id"].rsplit("-t", 1)
        if sid != cur_sid:  # the last scene read is kept: a scene's pairs follow one another
            img = _rgb(folder / r["query"])
            lab = np.asarray(Image.open(folder / r["query"].replace(".png", "_labels.png")))
            work, _ = _letterbox(img, size)  # as cache_scene_inputs made the full view
            lab, _ = _letterbox(lab, size, nearest=True)
            cur_sid = sid
        t = centernet_targets((lab == int(k) + 1).astype(np.uint8), g, g)
        if len(t["centres"]) != 1:
            continue  # the target is hidden, or too small to label
        ref_img = _rgb(folder / r["ref"])
        ref = det.reference_features(ref_img, r.get("ref_bbox"))
        if ref.embedding is None:
            raise ValueError("the target head needs a detector with an appearance head")
        idx = cache_offset + 2 * int(sid.rsplit("-", 1)[1])
        best = best_descriptor_map(inputs[idx, :64].float(), ref.cells)
        colour = torch.from_numpy(colour_backprojection(work, ref.hist))[None]
        items.append({"index": idx, "emb": ref.embedding.clone(), "best": best.half(),
                      "colour": colour.half(), "targets": t})  # fmt: skip
        if progress:
            progress(n, len(rows))
    return items


def train_target_head(det: LiteDetector, items: list[dict], inputs: torch.Tensor, steps: int, batch: int = 16,
                      lr: float = 2e-3, seed: int = 0, val_share: float = 0.05, progress=None,
                      time_budget_s: float | None = None, init: TargetHead | None = None):  # fmt: skip
    """Fit a TargetHead with :func:`head_loss` on :func:`target_pairs` items.

    The proposal and appearance heads of ``det`` stay frozen. Returns the head and a log
    whose ``val`` holds held-out losses and ``peak_hit``: the share of held-out pairs whose
    highest target-heatmap cell lies on the target (its foreground share >= 0.25). The
    evaluation with the best ``peak_hit`` is kept.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = init or TargetHead()
    # Split by scene, so no held-out scene was seen with another target.
    scenes = sorted({it["index"] for it in items})
    held = set(rng.choice(scenes, max(1, int(len(scenes) * val_share)), replace=False).tolist())
    val = [i for i, it in enumerate(items) if it["index"] in held]
    tr = [i for i, it in enumerate(items) if it["index"] not in held]
    frozen: dict[int, torch.Tensor] = {}

    def batch_inputs(idx: list[int]) -> torch.Tensor:
        scene = [items[i]["index"] for i in idx]
        with torch.no_grad():
            missing = [s for s in dict.fromkeys(scene) if s not in frozen]
            if missing:
                x = inputs[missing].float()
                for s, o in zip(missing, det.head(x), strict=True):
                    frozen[s] = o.half()
            inp = inputs[scene].float()
            out = torch.stack([frozen[s] for s in scene]).float()
            emb = torch.stack([items[i]["emb"] for i in idx])
            best = torch.stack([items[i]["best"] for i in idx]).float()
            colour = torch.stack([items[i]["colour"] for i in idx]).float()
            return target_inputs(inp, out, det.appearance(inp), emb, best, colour)

    opt, sched = _one_cycle(head, lr, steps)
    log: dict = {"train": [], "val": []}

    def evaluate() -> dict:
        head.eval()
        tot, hits = {}, []
        with torch.no_grad():
            for a in range(0, len(val), 64):
                idx = val[a : a + 64]
                out = head(batch_inputs(idx))
                tg = [items[i]["targets"] for i in idx]
                _, parts = head_loss(out, tg)
                for key, v in parts.items():
                    tot[key] = tot.get(key, 0.0) + v * len(idx)
                for o, t in zip(out, tg, strict=True):
                    cell = int(o[0].flatten().argmax())
                    hits.append(float(t["fg"].flatten()[cell] >= 0.25))
        head.train()
        rec = {key: v / len(val) for key, v in tot.items() if key != "B"}
        rec["peak_hit"] = float(np.mean(hits))
        return rec

    def draw():
        idx = rng.choice(tr, min(batch, len(tr)), replace=False).tolist()
        return batch_inputs(idx), [items[i]["targets"] for i in idx]

    def missed(rec):
        return -rec["peak_hit"]

    _fit_head(
        head, opt, sched, steps, draw, evaluate, missed, log, progress, time_budget_s, loss_fn=head_loss
    )
    log["pairs"] = {"train": len(tr), "val": len(val)}
    return head, log
