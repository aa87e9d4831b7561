"""The second stage's verifier: a small CNN on RGB crops, InfoNCE against the scene's other objects."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from dvmcli.train.detector.common import (
    _fit_head,
    _held_out,
    _instance_boxes,
    _one_cycle,
    _rgb,
    _scene_pairs,
    _scenes,
    _shaken,
)


def verifier_items(folder: Path, limit: int | None = None, seed: int = 0, start: int = 0,
                   candidates: int = 6, progress=None) -> dict:  # fmt: skip
    """Training items of the verifier (:class:`~dvmcli.detect.verify.VerifyNet`) from one folder.

    The scene pairs ``start`` to ``start + limit`` whose target is visible. Per pair: the
    reference's crop around its box (shaken by 5%), and ``candidates`` crops of the query, the
    target's first (its box shaken by 12%), then up to ``candidates - 2`` other objects of the
    scene (targets, distractors and occluders, from the instance masks, shaken alike), then
    random squares of 20-90 px. Returns ``refs`` ``(N, 64, 64, 4)`` and ``cands``
    ``(N, candidates, 64, 64, 4)`` uint8 (:func:`~dvmcli.detect.verify.verify_crop`) and
    ``group`` ``(N,)`` (the pair's index).
    """
    from dvmcli.detect.verify import verify_crop

    folder = Path(folder)
    rng = np.random.default_rng(seed)
    scenes = {s["image"]: s for s in _scenes(folder)}
    rows = _scene_pairs(folder)
    rows = rows[start : start + limit] if limit else rows[start:]
    refs, cands, groups = [], [], []
    last: tuple[str, np.ndarray, dict] | None = None
    for n, r in enumerate(rows):
        scene = scenes.get(r["query"])
        if scene is None:
            continue
        if last is None or last[0] != r["query"]:
            labels = np.asarray(Image.open(folder / scene["masks"]))
            last = (r["query"], _rgb(folder / r["query"]), _instance_boxes(labels))
        _, q, inst = last
        value = next((t["mask_value"] for t in scene["targets"] if t["object"] == r.get("object")), None)
        if value is None or value not in inst:
            continue
        refs.append(verify_crop(_rgb(folder / r["ref"]), _shaken(rng, r["ref_bbox"], 0.05)))
        c = [verify_crop(q, _shaken(rng, r["bbox"], 0.12))]
        others = [v for v in inst if v != value]
        rng.shuffle(others)
        c += [verify_crop(q, _shaken(rng, inst[v], 0.12)) for v in others[: candidates - 2]]
        h, w = q.shape[:2]
        while len(c) < candidates:
            side = rng.uniform(20, 90)
            x, y = rng.uniform(0, max(w - side, 1)), rng.uniform(0, max(h - side, 1))
            c.append(verify_crop(q, (x, y, x + side, y + side)))
        cands.append(np.stack(c))
        groups.append(n)
        if progress:
            progress(n + 1, len(rows))
    if not refs:
        raise ValueError(f"{folder}: no scene pair from {start} on shows its target: nothing to verify")
    return {"refs": torch.from_numpy(np.stack(refs)), "cands": torch.from_numpy(np.stack(cands)),
            "group": torch.tensor(groups)}  # fmt: skip


class _Trained(torch.nn.Module):
    """The verifier as :func:`_fit_head` drives it: one batch in (references, then candidates),
    computing in ``dtype``."""

    def __init__(self, net, dtype: torch.dtype):
        super().__init__()
        self.net, self.dtype = net, dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x, self.dtype)


def _augment(rng: np.random.Generator, crops: torch.Tensor) -> torch.Tensor:
    """Network inputs of uint8 crops ``(N, S, S, 4)``: per crop a brightness gain and a colour
    cast (the scenes' lights differ from the reference's), then one quarter turn and flip for all
    (the object's pose differs anyway)."""
    from dvmcli.detect.verify import standardise

    x = crops.permute(0, 3, 1, 2).float() / 255.0
    n = len(x)
    gain = torch.from_numpy(np.exp(rng.normal(0, 0.25, (n, 1, 1, 1)))).float()
    cast = torch.from_numpy(1 + rng.normal(0, 0.08, (n, 3, 1, 1))).float()
    x[:, :3] = (x[:, :3] * gain * cast).clamp(0, 1)
    x = torch.rot90(x, int(rng.integers(4)), (2, 3))
    if rng.random() < 0.5:
        x = x.flip(3)
    return standardise(x.contiguous())


def _target_closest(sim: torch.Tensor) -> torch.Tensor:
    """``(B, C)`` similarities, the target first -> ``(B,)`` float, 1 where the target is strictly
    the closest. Ties are misses: a collapsed network (every embedding alike) ties everywhere,
    and argmax would count each tie as a hit on candidate 0, the target."""
    return (sim[:, 0] > sim[:, 1:].amax(1)).float()


def verifier_loss(emb: torch.Tensor, batch: int, tau: float = 0.1) -> tuple[torch.Tensor, dict]:
    """InfoNCE of each reference against its own candidates (the first is the target) and the
    other references' targets. ``emb``: ``(batch + batch * C, D)`` unit embeddings, the
    references first, then each one's ``C`` candidates."""
    ref, cand = emb[:batch], emb[batch:].view(batch, -1, emb.shape[1])
    own = (cand * ref[:, None]).sum(-1) / tau
    other = (ref @ cand[:, 0].T / tau).masked_fill(torch.eye(batch, dtype=torch.bool), -1e4)
    logits = torch.cat([own, other], 1)
    loss = F.cross_entropy(logits, torch.zeros(batch, dtype=torch.long))
    return loss, {"top1": float(_target_closest(own).mean())}


def train_verifier(items: dict, steps: int, batch: int = 32, lr: float = 2e-3, seed: int = 0,
                   val_share: float = 0.05, precision: str | None = None, progress=None,
                   time_budget_s: float | None = None, init=None):  # fmt: skip
    """Fit a :class:`~dvmcli.detect.verify.VerifyNet` on :func:`verifier_items` items:
    :func:`verifier_loss` (InfoNCE, temperature 0.1), AdamW, one-cycle schedule.

    Held out: ``val_share`` of the pairs. Each evaluation records the share of held-out pairs
    whose target is the closest of its candidates (``top1``); the best is kept. ``precision``:
    what the convolutions compute in while training (:func:`dvmcli.features.compute_dtype`;
    "auto": bfloat16 where the CPU has it natively, which halves the time).
    """
    from dvmcli.detect.verify import VerifyNet, verify_tensor
    from dvmcli.features import compute_dtype

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = init or VerifyNet()
    model = _Trained(net, compute_dtype(precision))
    n = len(items["refs"])
    # Each item is one pair; a single pair is trained on and not held out.
    val, tr = _held_out(rng, np.arange(n), val_share) if n > 1 else (np.zeros(0, int), np.arange(n))
    refs, cands = items["refs"], items["cands"]
    C = cands.shape[1]
    b = min(batch, len(tr))
    opt, sched = _one_cycle(net, lr, steps)
    log: dict = {"train": [], "val": []}

    def evaluate() -> dict:
        model.eval()
        hits = []
        with torch.no_grad():
            for a in range(0, len(val), 64):
                idx = val[a : a + 64]
                er = net(verify_tensor(refs[idx]))
                ec = net(verify_tensor(cands[idx].flatten(0, 1))).view(len(idx), C, -1)
                hits.append(_target_closest((ec * er[:, None]).sum(-1)))
        model.train()
        return {"top1": float(torch.cat(hits).mean()) if hits else 0.0}

    def draw():
        idx = rng.choice(tr, b, replace=False)
        # References and candidates turn independently: their poses differ anyway.
        x = torch.cat([_augment(rng, refs[idx]), _augment(rng, cands[idx].flatten(0, 1))])
        return x, b

    _fit_head(model, opt, sched, steps, draw, evaluate, lambda rec: -rec["top1"], log, progress,
              time_budget_s, loss_fn=lambda emb, bb: verifier_loss(emb, bb))  # fmt: skip
    log["pairs"] = {"train": int(len(tr)), "val": int(len(val))}
    return net, log
