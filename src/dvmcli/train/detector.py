"""Training the lite detector on `dvm synth --scenes` folders.

Two stages, both on frozen XFeat maps:

1. :func:`cache_scene_inputs` renders nothing: it reads the scenes, makes a
   zoomed-in crop of each beside the full scene (so objects cover 5-35 cells),
   and stores the head's inputs and CenterNet targets (objects and their
   boxes from the instance masks) once, as half floats.
2. :func:`train_head` fits :class:`~dvmcli.detect.lite.ProposalHead` with
   CenterNet's losses (penalty-reduced focal loss on the centre heatmap, L1 on
   offset and log size at the centres) plus binary cross-entropy on the
   foreground map. :func:`fit_rankers` then runs the detector on scene pairs
   and fits one logistic regression per ranking of :data:`RANKINGS` (a proposal
   with IoU >= 0.5 to the target is a positive).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from dvmcli.detect.lite import (
    RANK_FEATURES,
    RANKINGS,
    LiteDetector,
    ProposalHead,
    TargetHead,
    detector_parts,
)
from dvmcli.detect.maps import STRIDE, best_descriptor_map, colour_backprojection, head_inputs, target_inputs
from dvmcli.eval.metrics import box_iou

__all__ = [
    "cache_scene_inputs", "centernet_targets", "collect_rank_data", "fit_listwise", "fit_rankers",
    "head_loss", "target_pairs", "train_head", "train_lite_detector", "train_target_head", "refine_items",
    "train_refine_head", "collect_fusion_data", "fit_fusion", "verifier_items", "verifier_loss",
    "train_verifier",
]  # fmt: skip


def centernet_targets(labels: np.ndarray, hc: int, wc: int) -> dict[str, np.ndarray]:
    """Per-cell targets from an instance-label image ``(H, W)`` (0: background), for a ``(hc, wc)`` grid.

    Returns ``heat (hc, wc)`` (Gaussian bumps, exactly 1 at each centre cell),
    ``fg (hc, wc)`` (fraction of object pixels), ``centres (K, 2)`` (row, col),
    ``offset (K, 2)`` (x, y sub-cell fraction) and ``size (K, 2)`` (log w, log h in cells).
    """
    H, W = labels.shape
    sx, sy = wc / W, hc / H
    heat = np.zeros((hc, wc), np.float32)
    centres, offsets, sizes = [], [], []
    yy, xx = np.mgrid[0:hc, 0:wc]
    for v in np.unique(labels):
        if v == 0:
            continue
        ys, xs = np.nonzero(labels == v)
        if len(xs) < 12:
            continue
        x0, x1, y0, y1 = xs.min() * sx, (xs.max() + 1) * sx, ys.min() * sy, (ys.max() + 1) * sy
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        c, r = min(int(cx), wc - 1), min(int(cy), hc - 1)
        sigma = max(0.5, max(x1 - x0, y1 - y0) / 6)
        heat = np.maximum(heat, np.exp(-((xx - c) ** 2 + (yy - r) ** 2) / (2 * sigma**2)))
        heat[r, c] = 1.0
        centres.append((r, c))
        offsets.append((min(max(cx - c, 0.01), 0.99), min(max(cy - r, 0.01), 0.99)))
        sizes.append((math.log(max(x1 - x0, 0.25)), math.log(max(y1 - y0, 0.25))))
    fg = cv2.resize((labels > 0).astype(np.float32), (wc, hc), interpolation=cv2.INTER_AREA)
    return {
        "heat": heat,
        "fg": fg,
        "centres": np.asarray(centres, np.int64).reshape(-1, 2),
        "offset": np.asarray(offsets, np.float32).reshape(-1, 2),
        "size": np.asarray(sizes, np.float32).reshape(-1, 2),
    }


def _zoom(rng, img, lab, targets):
    """A square crop around a random target, 45-80% of the scene's side."""
    H, W = lab.shape
    side = int(rng.uniform(0.45, 0.8) * min(H, W))
    if targets:
        b = targets[int(rng.integers(len(targets)))]["bbox"]
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    else:
        cx, cy = W / 2, H / 2
    x0 = int(np.clip(cx - side / 2 + rng.uniform(-0.15, 0.15) * side, 0, W - side))
    y0 = int(np.clip(cy - side / 2 + rng.uniform(-0.15, 0.15) * side, 0, H - side))
    return img[y0 : y0 + side, x0 : x0 + side], lab[y0 : y0 + side, x0 : x0 + side]


@torch.inference_mode()
def cache_scene_inputs(folders: list[Path], out: Path | None = None, size: int = 320, seed: int = 0,
                       progress=None) -> dict:  # fmt: skip
    """Head inputs and targets of every scene (and one zoomed crop of it); also saved to ``out`` if given."""
    from dvmcli.features import get_extractor

    ext = get_extractor("xfeat")
    rng = np.random.default_rng(seed)
    items = []
    for folder in folders:
        items += [(Path(folder), sc) for sc in _scenes(folder)]
    inputs, targets = [], []
    t0 = time.perf_counter()
    for n, (folder, sc) in enumerate(items, 1):
        img = _rgb(folder / sc["image"])
        lab = np.asarray(Image.open(folder / sc["masks"]))
        for view in (0, 1):
            im, lb = (img, lab) if view == 0 else _zoom(rng, img, lab, sc["targets"])
            work = cv2.resize(im, (size, size), interpolation=cv2.INTER_LINEAR)
            lb = cv2.resize(lb, (size, size), interpolation=cv2.INTER_NEAREST)
            x = torch.from_numpy(work).permute(2, 0, 1)[None].float() / 255
            inp = head_inputs(ext, x)[0]
            inputs.append(inp.half())
            targets.append(centernet_targets(lb, size // STRIDE, size // STRIDE))
        if progress:
            progress(n, len(items))
    data = {"inputs": torch.stack(inputs), "targets": targets, "size": size,
            "scenes": len(items), "wall_s": time.perf_counter() - t0}  # fmt: skip
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        torch.save(data, out)
    return data


def _warmup(steps: int) -> float:
    """OneCycle's warm-up share: 5%, but at least two steps (it divides by the warm-up length)."""
    return min(0.5, max(0.05, 2.5 / max(steps, 1)))


def _one_cycle(module: torch.nn.Module, lr: float, steps: int):
    """The optimiser every part here trains with: AdamW (weight decay 1e-4) and a one-cycle
    schedule peaking at ``lr`` over ``steps`` (:func:`_warmup`)."""
    opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=_warmup(steps))
    return opt, sched


def head_loss(out: torch.Tensor, targets: list[dict]) -> tuple[torch.Tensor, dict]:
    """CenterNet losses on a batch: ``out`` ``(B, 6, h, w)``, one target dict per item."""
    B = out.shape[0]
    heat_gt = torch.stack([torch.from_numpy(t["heat"]) for t in targets])
    fg_gt = torch.stack([torch.from_numpy(t["fg"]) for t in targets])
    p = torch.sigmoid(out[:, 0]).clamp(1e-4, 1 - 1e-4)
    pos = heat_gt >= 1.0
    n_pos = max(int(pos.sum()), 1)
    focal = (
        -(torch.log(p) * (1 - p) ** 2 * pos).sum()
        - (torch.log(1 - p) * p**2 * (1 - heat_gt) ** 4 * ~pos).sum()
    )
    focal = focal / n_pos
    off_l, size_l = out.new_zeros(()), out.new_zeros(())
    for b, t in enumerate(targets):
        if len(t["centres"]) == 0:
            continue
        r, c = torch.from_numpy(t["centres"][:, 0]), torch.from_numpy(t["centres"][:, 1])
        off = torch.sigmoid(out[b, 1:3, r, c]).T
        off_l = off_l + F.l1_loss(off, torch.from_numpy(t["offset"]), reduction="sum")
        size_l = size_l + F.l1_loss(out[b, 3:5, r, c].T, torch.from_numpy(t["size"]), reduction="sum")
    off_l, size_l = off_l / n_pos, size_l / n_pos
    fg_l = F.binary_cross_entropy_with_logits(out[:, 5], fg_gt)
    loss = focal + off_l + 0.5 * size_l + fg_l
    parts = {
        k: float(v.detach()) for k, v in (("focal", focal), ("offset", off_l), ("size", size_l), ("fg", fg_l))
    }
    parts["B"] = B
    return loss, parts


def train_head(cache: dict, steps: int, batch: int = 16, lr: float = 2e-3, seed: int = 0,
               init: ProposalHead | None = None, val_share: float = 0.05, progress=None,
               time_budget_s: float | None = None) -> tuple[ProposalHead, dict]:  # fmt: skip
    """Fit a ProposalHead on cached inputs; returns it and a log with held-out losses."""
    torch.manual_seed(seed)
    head = init or ProposalHead()
    X, T = cache["inputs"], cache["targets"]
    n = len(T)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_val = max(1, int(n * val_share))
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    opt, sched = _one_cycle(head, lr, steps)
    log = {"train": [], "val": []}

    def evaluate():
        head.eval()
        tot, k = {}, 0
        with torch.no_grad():
            for i in range(0, len(val_idx), 64):
                idx = val_idx[i : i + 64]
                _, parts = head_loss(head(X[idx].float()), [T[j] for j in idx])
                for key, v in parts.items():
                    tot[key] = tot.get(key, 0.0) + v * len(idx)
                k += len(idx)
        head.train()
        return {key: v / k for key, v in tot.items() if key != "B"}

    def draw():
        idx = rng.choice(tr_idx, batch, replace=False)
        return X[idx].float(), [T[j] for j in idx]

    # The held-out loss rises once the head overfits: keep its best evaluation.
    def held_out_loss(rec):
        return rec["focal"] + rec["offset"] + 0.5 * rec["size"] + rec["fg"]

    _fit_head(head, opt, sched, steps, draw, evaluate, held_out_loss, log, progress, time_budget_s)
    return head, log


def _fit_head(head, opt, sched, steps: int, draw, evaluate, score, log: dict, progress=None,
              time_budget_s: float | None = None, loss_fn=head_loss) -> dict:  # fmt: skip
    """The loop the heads share: ``loss_fn`` (:func:`head_loss`) on ``draw()`` batches
    (``(inputs, targets)``), an ``evaluate()`` record every 500 steps and at the end, and the
    weights of the record with the lowest ``score(record)`` kept. Returns ``log``, filled."""
    t0 = time.perf_counter()
    head.train()
    done, best = 0, None
    for step in range(steps):
        x, targets = draw()
        loss, parts = loss_fn(head(x), targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        done = step + 1
        if step % 50 == 0:
            log["train"].append({"step": step, "loss": float(loss.detach()), **parts})
        last = step + 1 == steps or bool(time_budget_s and time.perf_counter() - t0 > time_budget_s)
        if (step + 1) % 500 == 0 or last:
            rec = {"step": step + 1, "wall_s": time.perf_counter() - t0, **evaluate()}
            log["val"].append(rec)
            if best is None or score(rec) < best[0]:
                state = {k: v.detach().clone() for k, v in head.state_dict().items()}
                best = (score(rec), step + 1, state)
        if progress:
            progress(step + 1, steps, float(loss.detach()))
        if last:
            break
    if best is not None:
        head.load_state_dict(best[2])
        log["best_step"] = best[1]
    head.eval()
    log["steps"], log["wall_s"] = done, time.perf_counter() - t0
    return log


def collect_rank_data(det: LiteDetector, folder: Path, limit: int | None = None, progress=None):
    """Ranking inputs, labels (IoU >= 0.5), image index and IoU with the target of every proposal
    on a folder's scene pairs: ``(N, F)``, ``(N,)``, ``(N,)``, ``(N,)``."""
    folder = Path(folder)
    rows = _scene_pairs(folder)
    rows = rows[:limit] if limit else rows
    feats, labels, groups, ious = [], [], [], []
    for n, r in enumerate(rows):
        q = _rgb(folder / r["query"])
        ref = _rgb(folder / r["ref"])
        boxes, f, _ = det.proposals(q, r.get("prompt"), ref, r.get("ref_bbox"))
        if not len(boxes):
            continue
        feats.append(f)
        iou = np.array([box_iou(b, r["bbox"]) for b in boxes], np.float64)
        ious.append(iou)
        labels.append((iou >= 0.5).astype(np.float64))
        groups.append(np.full(len(boxes), n))
        if progress:
            progress(n + 1, len(rows))
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(groups), np.concatenate(ious)


def _jsonl(path: Path) -> list[dict]:
    """The rows of a .jsonl file (blank lines skipped)."""
    return [json.loads(x) for x in Path(path).read_text().splitlines() if x.strip()]


def _scene_pairs(folder: Path) -> list[dict]:
    """The rows of a `dvm synth --scenes` folder's scene_pairs.jsonl."""
    return _jsonl(Path(folder) / "scene_pairs.jsonl")


def _scenes(folder: Path) -> list[dict]:
    """The rows of a `dvm synth --scenes` folder's scenes.jsonl."""
    return _jsonl(Path(folder) / "scenes.jsonl")


def _held_out(rng: np.random.Generator, groups: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the held-out and the training items: ``share`` of the groups (at least one),
    each with all its items."""
    ids = np.unique(groups)
    held = rng.choice(ids, max(1, int(len(ids) * share)), replace=False)
    is_val = np.isin(groups, held)
    return np.nonzero(is_val)[0], np.nonzero(~is_val)[0]


def _rgb(path: Path) -> np.ndarray:
    """A rendered image as ``(H, W, 3)`` uint8 RGB."""
    return np.asarray(Image.open(path).convert("RGB"))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3) -> tuple[np.ndarray, float]:
    """Weights and bias of an L2-regularised logistic regression (L-BFGS)."""
    Xt, yt = torch.as_tensor(X, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
    w = torch.zeros(X.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(Xt @ w + b, yt) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy(), float(b.detach())


def fit_listwise(X: np.ndarray, ious: np.ndarray, groups: np.ndarray, hidden: int = 16,
                 steps: int = 300, lr: float = 1e-2, weight_decay: float = 1e-3,
                 seed: int = 0) -> dict[str, np.ndarray]:  # fmt: skip
    """A one-hidden-layer scorer trained listwise: per image, the softmax over its proposals
    against the target distribution IoU * [IoU >= 0.5] (ListNet), images without a hit left out.

    ``X`` ``(N, F)``, ``ious`` ``(N,)``, ``groups`` ``(N,)`` image ids. Returns ``w1 (H, F)``,
    ``b1 (H,)``, ``w2 (H,)``, ``b2 ()`` with the feature standardisation folded into ``w1``, ``b1``.
    """
    torch.manual_seed(seed)
    _, g = np.unique(groups, return_inverse=True)
    hit = np.zeros(g.max() + 1, bool)
    np.logical_or.at(hit, g, ious >= 0.5)
    keep = hit[g]
    if not keep.any():
        raise ValueError("no image has a proposal with IoU >= 0.5: nothing to rank listwise")
    x = torch.as_tensor(X[keep], dtype=torch.float64)
    _, gi = np.unique(g[keep], return_inverse=True)
    gi = torch.as_tensor(gi)
    n_groups = int(gi.max()) + 1
    t = torch.as_tensor(np.where(ious[keep] >= 0.5, ious[keep], 0.0))
    t = t / torch.zeros(n_groups, dtype=torch.float64).index_add_(0, gi, t)[gi]
    mu, sd = x.mean(0), x.std(0) + 1e-6
    nn = torch.nn
    net = nn.Sequential(nn.Linear(X.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, 1)).double()
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    xs = (x - mu) / sd
    for _ in range(steps):
        z = net(xs)[:, 0]
        zmax = torch.full((n_groups,), -torch.inf, dtype=z.dtype).scatter_reduce(0, gi, z.detach(), "amax")
        e = torch.exp(z - zmax[gi])
        log_norm = torch.log(torch.zeros(n_groups, dtype=z.dtype).index_add_(0, gi, e)) + zmax
        loss = -(t * (z - log_norm[gi])).sum() / n_groups
        opt.zero_grad()
        loss.backward()
        opt.step()
    w1, b1 = net[0].weight.detach(), net[0].bias.detach()
    return {"w1": (w1 / sd).numpy(), "b1": (b1 - (w1 / sd) @ mu).numpy(),
            "w2": net[2].weight.detach()[0].numpy(), "b2": net[2].bias.detach()[0].numpy()}  # fmt: skip


def fit_rankers(X: np.ndarray, y: np.ndarray, groups: np.ndarray | None = None,
                ious: np.ndarray | None = None, hidden: int = 16, seed: int = 0,
                ensemble: int = 4) -> dict[str, torch.Tensor]:  # fmt: skip
    """One ranker per ranking, on the features it uses (the others weigh zero).

    With ``groups`` and ``ious`` (and ``hidden > 0``): the mean of ``ensemble``
    :func:`fit_listwise` scorers of different seeds (one network: their hidden units side by
    side, output weights divided by their number), calibrated into a probability by a
    logistic regression on its score; else logistic regressions on the labels ``y``.
    """
    out = {}
    for name, used in RANKINGS.items():
        cols = [RANK_FEATURES.index(f) for f in used]
        # Listwise needs an image whose proposals hold the target (a tiny fit may have none).
        if groups is None or ious is None or hidden <= 0 or not (ious >= 0.5).any():
            w_sub, b = fit_logistic(X[:, cols], y)
            w = np.zeros(len(RANK_FEATURES))
            w[cols] = w_sub
            out[f"{name}.w"] = torch.tensor(w, dtype=torch.float32)
            out[f"{name}.b"] = torch.tensor(b, dtype=torch.float32)
            continue
        nets = [fit_listwise(X[:, cols], ious, groups, hidden=hidden, seed=seed + k) for k in range(ensemble)]
        m = {"w1": np.concatenate([n["w1"] for n in nets]), "b1": np.concatenate([n["b1"] for n in nets]),
             "w2": np.concatenate([n["w2"] for n in nets]) / ensemble,
             "b2": np.mean([n["b2"] for n in nets])}  # fmt: skip
        w1 = np.zeros((hidden * ensemble, len(RANK_FEATURES)))
        w1[:, cols] = m["w1"]
        score = np.maximum(X[:, cols] @ m["w1"].T + m["b1"], 0) @ m["w2"] + m["b2"]
        a, c = fit_logistic(score[:, None], y)
        parts = {"w1": w1, "b1": m["b1"], "w2": m["w2"], "b2": m["b2"], "a": a[0], "c": c}
        for k, v in parts.items():
            out[f"{name}.{k}"] = torch.tensor(np.asarray(v), dtype=torch.float32)
    return out


def train_lite_detector(folders: list[Path], out: Path, steps: int = 5000, batch: int = 16,
                        lr: float = 2e-3, time_budget_s: float | None = None, rank_pairs: int = 1500,
                        seed: int = 0, init: str | None = None, cache: Path | None = None,
                        app_steps: int = 1500, app_pairs: int = 4000, target_steps: int = 3000,
                        target_pairs_n: int = 8000, rank_hidden: int = 16, refine_steps: int = 0,
                        refine_pairs: int = 8000, verify_steps: int = 0, verify_pairs: int = 30000,
                        progress=None) -> dict:  # fmt: skip
    """The lite detector's four parts on `dvm synth --scenes` folders, into one safetensors file.

    1. The proposal head: ``steps`` steps (0: the head of ``init``).
    2. The appearance head: ``app_steps`` steps on ``app_pairs`` scene pairs
       (0: the one of ``init``, if any).
    3. The target head: ``target_steps`` steps on ``target_pairs_n`` scene pairs
       (0: the one of ``init``, if any); it reads the appearance head.
    4. The rankers, always refitted, on ``rank_pairs`` scene pairs: listwise networks with
       ``rank_hidden`` hidden units (0: logistic regressions).
    5. The second stage's refinement head: ``refine_steps`` steps on the ``refine_pairs`` scene
       pairs that follow the rank pairs (0: the one of ``init``, if any); then, where there is
       one, the fusion of the two stages' scores, refitted on the rank pairs.
    6. The second stage's verifier: ``verify_steps`` steps on the ``verify_pairs`` scene pairs
       that follow the rank pairs (0: the one of ``init``, if any); the fusion then weighs its
       cosine too.

    ``cache``: a .pt file of the head's cached inputs to read (if it exists) or write.
    ``progress(stage, done, total)`` with stage in "cache", "head", "appearance pairs",
    "appearance", "target pairs", "target", "rank", "refine pairs", "refine", "verify pairs",
    "verify", "fusion".
    """
    from safetensors.torch import save_file

    from dvmcli.detect.refine import refine_parts
    from dvmcli.detect.verify import verify_parts
    from dvmcli.weights import load_state_dict, resolve_weights, with_prefix

    if not folders:
        raise ValueError("no scene folders given")
    for f in folders:
        if not (Path(f) / "scenes.jsonl").is_file() or not (Path(f) / "scene_pairs.jsonl").is_file():
            raise ValueError(f"{f}: not a `dvm synth --scenes` folder (scenes.jsonl, scene_pairs.jsonl)")
    if init is None and (steps == 0 or app_steps == 0):
        raise ValueError("steps=0 or app_steps=0 keeps a part of an existing detector: give init")
    t0 = time.perf_counter()
    head, app, tgt, refiner, verifier = ProposalHead(), None, None, None, None
    if init is not None:
        init_state = load_state_dict(resolve_weights(init).path)
        head_state, app, tgt, _ = detector_parts(init_state)
        refiner, _ = refine_parts(init_state)
        verifier = verify_parts(init_state)
        head.load_state_dict(head_state)
    log: dict = {"steps": 0}
    app_log: dict = {"steps": 0}
    tgt_log: dict = {"steps": 0}

    def tick(stage):
        return progress and (lambda n, t, *_: progress(stage, n, t))

    if target_steps > 0 and app is None and app_steps == 0:
        raise ValueError("the target head reads the appearance head: train one (app_steps > 0) or --init one")
    if steps > 0 or app_steps > 0 or target_steps > 0:
        if cache is not None and Path(cache).is_file():
            data = torch.load(cache, weights_only=False)
        else:
            data = cache_scene_inputs(folders, cache, seed=seed, progress=tick("cache"))
        if steps > 0:
            head, log = train_head(data, steps, batch, lr, seed, init=head, time_budget_s=time_budget_s,
                                   progress=tick("head"))  # fmt: skip
        # Where each folder's scenes start in the cache (cache_scene_inputs: two views a scene).
        scenes = [len(_scenes(f)) for f in folders]
        offsets = [2 * sum(scenes[:k]) for k in range(len(folders))]
        if app_steps > 0:
            items = []
            per = max(1, app_pairs // len(folders))
            for f, offset in zip(folders, offsets, strict=True):
                items += appearance_pairs(
                    Path(f), data["inputs"], offset, limit=per, progress=tick("appearance pairs")
                )
            app, app_log = train_appearance(items, app_steps, seed=seed, progress=tick("appearance"),
                                            time_budget_s=time_budget_s)  # fmt: skip
        if target_steps > 0:
            frozen = LiteDetector(head=head, appearance=app)  # the heads given: no weights are read
            items = []
            per = max(1, target_pairs_n // len(folders))
            for f, offset in zip(folders, offsets, strict=True):
                items += target_pairs(frozen, Path(f), data["inputs"], offset, limit=per,
                                      progress=tick("target pairs"))  # fmt: skip
            if not items:
                raise ValueError("no scene pair shows its target: nothing to train the target head on")
            tgt, tgt_log = train_target_head(frozen, items, data["inputs"], target_steps, batch, lr,
                                             seed, progress=tick("target"),
                                             time_budget_s=time_budget_s)  # fmt: skip
        del data
    det = LiteDetector(head=head, appearance=app, target=tgt)
    Xs, ys, gs, ious = [], [], [], []
    per = max(1, rank_pairs // len(folders))
    for k, f in enumerate(folders):
        X, y, g, iou = collect_rank_data(det, Path(f), per, tick("rank"))
        Xs.append(X)
        ys.append(y)
        gs.append(g + k * 10**7)  # image ids unique across folders
        ious.append(iou)
    X, y = np.concatenate(Xs), np.concatenate(ys)
    rankers = fit_rankers(X, y, np.concatenate(gs), np.concatenate(ious), hidden=rank_hidden, seed=seed)
    ref_log: dict = {"steps": 0}
    fusion: dict = {}
    if refine_steps > 0:
        if app is None or tgt is None:
            raise ValueError(
                "the refinement head reads the appearance and target heads: train them or --init them"
            )
        det = LiteDetector(head=head, appearance=app, target=tgt, ranker=rankers)
        parts, offset = [], 0
        for f in folders:
            try:
                it = refine_items(det, Path(f), max(1, refine_pairs // len(folders)), seed, start=per,
                                  progress=tick("refine pairs"))  # fmt: skip
            except ValueError:
                continue  # every pair of this folder went to the rankers
            it["group"] = it["group"] + offset
            offset = int(it["group"].max()) + 1
            parts.append(it)
        if not parts:
            raise ValueError(
                f"no scene pairs left after the {per} rank pairs per folder for the refinement head"
            )
        items = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        refiner, ref_log = train_refine_head(items, refine_steps, seed=seed, progress=tick("refine"),
                                             time_budget_s=time_budget_s)  # fmt: skip
        del items, parts
    ver_log: dict = {"steps": 0}
    if verify_steps > 0:
        parts = []
        for f in folders:
            try:
                it = verifier_items(Path(f), max(1, verify_pairs // len(folders)), seed, start=per,
                                    progress=tick("verify pairs"))  # fmt: skip
            except ValueError:
                continue  # every pair of this folder went to the rankers, or none shows its target
            parts.append(it)
        if not parts:
            raise ValueError(f"no scene pairs left after the {per} rank pairs per folder for the verifier")
        items = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        verifier, ver_log = train_verifier(items, verify_steps, seed=seed, progress=tick("verify"),
                                           time_budget_s=time_budget_s, init=verifier)  # fmt: skip
        del items, parts
    if refiner is not None:
        det = LiteDetector(head=head, appearance=app, target=tgt, ranker=rankers, refiner=refiner,
                           verifier=verifier)  # fmt: skip
        Xf, yf = [], []
        for f in folders:
            xf, lab, _ = collect_fusion_data(det, Path(f), per, tick("fusion"))
            Xf.append(xf)
            yf.append(lab)
        fusion = fit_fusion(np.concatenate(Xf), np.concatenate(yf))
    # Parts the run has none of are None (fusion is {} without a refinement head): left out.
    file_parts = {"head.": head, "app.": app, "tgt.": tgt, "rank.": rankers, "refine.": refiner,
                  "fuse.": fusion, "verify.": verifier}  # fmt: skip
    state = {}
    for prefix, part in file_parts.items():
        if part is not None:
            state.update(with_prefix(part, prefix))
    summary = {
        "model": "lite-detector", "folders": [str(f) for f in folders], "init": init,
        "head_steps": log.get("steps", 0), "head_best_step": log.get("best_step"),
        "head_val": (log.get("val") or [None])[-1], "appearance_steps": app_log.get("steps", 0),
        "appearance_val_top1": (app_log.get("val") or [{}])[-1].get("top1"),
        "target_steps": tgt_log.get("steps", 0), "target_best_step": tgt_log.get("best_step"),
        "target_val_peak_hit": max((v["peak_hit"] for v in tgt_log.get("val", [])), default=None),
        "rank_proposals": int(len(y)), "rank_positives": int(y.sum()),
        "refine_steps": ref_log.get("steps", 0), "refine_best_step": ref_log.get("best_step"),
        "refine_val": next((v for v in ref_log.get("val", []) if v["step"] == ref_log.get("best_step")),
                           None),
        "verify_steps": ver_log.get("steps", 0), "verify_best_step": ver_log.get("best_step"),
        "verify_val_top1": max((v["top1"] for v in ver_log.get("val", [])), default=None),
        "wall_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(out), metadata={"summary": json.dumps(summary)})
    return summary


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
    from dvmcli.detect.lite import REF_SIZES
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
            sx = size / lab.shape[1]
            lab = cv2.resize(lab, (size, size), interpolation=cv2.INTER_NEAREST)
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
    from dvmcli.detect.lite import AppearanceHead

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
            work = cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)
            lab = cv2.resize(lab, (size, size), interpolation=cv2.INTER_NEAREST)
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

    _fit_head(head, opt, sched, steps, draw, evaluate, missed, log, progress, time_budget_s)
    log["pairs"] = {"train": len(tr), "val": len(val)}
    return head, log


def _jitter(rng: np.random.Generator, box, n: int, shift: float = 0.2, scale: float = 0.3) -> np.ndarray:
    """``n`` boxes around ``box``: centre moved by N(0, shift) box sides, each side's length scaled
    by exp(N(0, scale)) on top of a common exp(N(0, scale / 2)): ``(n, 4)``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = x1 - x0, y1 - y0
    cx = (x0 + x1) / 2 + rng.normal(0, shift, n) * w
    cy = (y0 + y1) / 2 + rng.normal(0, shift, n) * h
    common = rng.normal(0, scale / 2, n)
    bw = w * np.exp(common + rng.normal(0, scale, n))
    bh = h * np.exp(common + rng.normal(0, scale, n))
    return np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)


def refine_items(det: LiteDetector, folder: Path, limit: int | None = None, seed: int = 0, top: int = 3,
                 jitters: int = 2, on_iou: float = 0.25, start: int = 0, shift: float = 0.2,
                 scale: float = 0.3, progress=None) -> dict:  # fmt: skip
    """Training items of the refinement head from one folder's scene pairs.

    The pairs ``start`` to ``start + limit``. Per pair, the candidates are the detector's ``top``
    best proposals (its real errors; ``top=0``: none, and the detector's first stage is not run),
    ``jitters`` boxes around the target (:func:`_jitter` with ``shift`` and ``scale``) and one
    around another target of the scene (a negative). Returns ``x``
    ``(N, REFINE_IN_CHANNELS, 16, 16)`` half floats, ``deltas`` ``(N, 4)`` to the target's box,
    ``on`` ``(N,)`` (IoU >= ``on_iou``), ``iou`` ``(N,)`` and ``group`` ``(N,)`` (the pair's index).
    """
    from dvmcli.detect.refine import box_deltas, refine_inputs

    folder = Path(folder)
    rng = np.random.default_rng(seed)
    rows = _scene_pairs(folder)
    by_scene: dict[str, list] = {}
    for r in rows:
        by_scene.setdefault(r["id"].rsplit("-t", 1)[0], []).append(r["bbox"])
    rows = rows[start : start + limit] if limit else rows[start:]
    xs, deltas, on, ious, groups = [], [], [], [], []
    for n, r in enumerate(rows):
        q = _rgb(folder / r["query"])
        ref_img = _rgb(folder / r["ref"])
        cands = []
        if top > 0:
            boxes, feats, _ = det.proposals(q, r.get("prompt"), ref_img, r.get("ref_bbox"))
            if len(boxes):
                cands.append(boxes[np.argsort(-det.rank(feats), kind="stable")[:top]].reshape(-1, 4))
        ref = det.reference_features(ref_img, r.get("ref_bbox"))
        gt = np.asarray(r["bbox"], np.float64)
        cands.append(_jitter(rng, gt, jitters, shift, scale))
        others = [b for b in by_scene[r["id"].rsplit("-t", 1)[0]] if box_iou(b, gt) < 0.1]
        if others:
            cands.append(_jitter(rng, others[rng.integers(len(others))], 1))
        c = np.concatenate(cands)
        h, w = q.shape[:2]
        c[:, [0, 2]] = c[:, [0, 2]].clip(0, w)
        c[:, [1, 3]] = c[:, [1, 3]].clip(0, h)
        c = c[(c[:, 2] - c[:, 0] >= 2) & (c[:, 3] - c[:, 1] >= 2)]
        if not len(c):
            continue
        x, windows = refine_inputs(det, q, c, ref)
        iou = np.array([box_iou(b, gt) for b in c])
        xs.append(x.half())
        deltas.append(torch.from_numpy(box_deltas(c, np.repeat(gt[None], len(c), 0), windows)).float())
        on.append(torch.from_numpy((iou >= on_iou).astype(np.float32)))
        ious.append(torch.from_numpy(iou).float())
        groups.append(torch.full((len(c),), n))
        if progress:
            progress(n + 1, len(rows))
    if not xs:
        raise ValueError(f"{folder}: no scene pair from {start} on to train the refinement head on")
    return {"x": torch.cat(xs), "deltas": torch.cat(deltas), "on": torch.cat(on), "iou": torch.cat(ious),
            "group": torch.cat(groups)}  # fmt: skip


def train_refine_head(items: dict, steps: int, batch: int = 64, lr: float = 1e-3, seed: int = 0,
                      val_share: float = 0.05, progress=None, time_budget_s: float | None = None,
                      init=None, reg_iou: float = 0.1):  # fmt: skip
    """Fit a :class:`~dvmcli.detect.refine.RefineHead` on :func:`refine_items` items.

    The box offsets are learned on candidates at IoU >= ``reg_iou`` with the target (a box on
    a part of it too), the on-target logit on all of them (labels ``items["on"]``).

    Held out: ``val_share`` of the pairs (all their candidates). Each evaluation records the
    losses, the share of on-target candidates at IoU >= 0.5 before and after refinement, their
    mean IoU after, and the on-target classifier's accuracy; the one with the most
    on-target candidates at IoU >= 0.5 after refinement is kept.
    """
    from dvmcli.detect.refine import RefineHead, apply_deltas, refine_loss

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = init or RefineHead()
    groups = items["group"].numpy()
    val, tr = _held_out(rng, groups, val_share)
    X, D, ON, IOU = items["x"], items["deltas"], items["on"], items["iou"]
    REG = IOU >= reg_iou
    opt, sched = _one_cycle(head, lr, steps)
    log: dict = {"train": [], "val": []}

    def evaluate() -> dict:
        head.eval()
        ys = []
        with torch.no_grad():
            for a in range(0, len(val), 256):
                ys.append(head(X[val[a : a + 256]].float()))
        head.train()
        y = torch.cat(ys)
        _, parts = refine_loss(y, D[val], ON[val], REG[val])
        on = ON[val].numpy() > 0.5
        # IoU after: the refined box against the target, both in crop sides around the candidate
        # (the candidate at the origin, the target at its offsets): IoU does not depend on the frame.
        cand = np.zeros((int(on.sum()), 4))
        side = np.ones((len(cand), 3))
        pred = apply_deltas(cand, y[on, :4].double().numpy(), side)
        true = apply_deltas(cand, D[val][on].double().numpy(), side)
        after = np.array([box_iou(a, b) for a, b in zip(pred, true, strict=True)])
        before = IOU[val].numpy()[on]
        acc = float(((y[:, 4] > 0).numpy() == on).mean())
        return {**parts, "hit_before": float((before >= 0.5).mean()),
                "hit_after": float((after >= 0.5).mean()), "iou_after": float(after.mean()),
                "cls_acc": acc}  # fmt: skip

    def draw():
        idx = torch.from_numpy(rng.choice(tr, min(batch, len(tr)), replace=False))
        return X[idx].float(), (D[idx], ON[idx], REG[idx])

    def missed(rec):
        return -rec["hit_after"]

    _fit_head(head, opt, sched, steps, draw, evaluate, missed, log, progress, time_budget_s,
              loss_fn=lambda y, t: refine_loss(y, *t))  # fmt: skip
    log["pairs"] = {"train": len(np.unique(groups[tr])), "val": len(np.unique(groups[val]))}
    return head, log


def collect_fusion_data(det: LiteDetector, folder: Path, limit: int | None = None, progress=None):
    """The second stage's candidates on a folder's scene pairs: ``(N, 2)``
    :func:`~dvmcli.detect.refine.fuse_inputs` (``(N, 3)`` with a verifier), ``(N,)`` labels (the
    refined box at IoU >= 0.5 with the target) and ``(N,)`` pair indices. ``det`` needs a
    refinement head."""
    from dvmcli.detect.refine import fuse_inputs

    if det.refiner is None or det.appearance is None or det.target is None:
        raise ValueError("the detector has no refinement head (or the heads it reads): nothing to fuse")
    folder = Path(folder)
    rows = _scene_pairs(folder)
    rows = rows[:limit] if limit else rows
    X, y, g = [], [], []
    for n, r in enumerate(rows):
        q = _rgb(folder / r["query"])
        ref_img = _rgb(folder / r["ref"])
        boxes, feats, _ = det.proposals(q, r.get("prompt"), ref_img, r.get("ref_bbox"))
        if len(boxes):
            p = det.rank(feats)
            order = np.argsort(-p, kind="stable")
            k = max(det.config.second_stage, 1)
            top, refined, p_on, sim = det.refine_best(q, ref_img, r.get("ref_bbox"), boxes, order, k)
            X.append(fuse_inputs(p[top], p_on, sim))
            y.append(np.array([box_iou(b, r["bbox"]) >= 0.5 for b in refined], np.float64))
            g.append(np.full(len(top), n))
        if progress:
            progress(n + 1, len(rows))
    if not X:
        raise ValueError(f"{folder}: no proposals on any scene pair")
    return np.concatenate(X), np.concatenate(y), np.concatenate(g)


def fit_fusion(X: np.ndarray, y: np.ndarray) -> dict[str, torch.Tensor]:
    """The second stage's score fusion (:func:`~dvmcli.detect.refine.fuse`): a logistic regression."""
    w, b = fit_logistic(X, y)
    return {"w": torch.tensor(w, dtype=torch.float32), "b": torch.tensor(b, dtype=torch.float32)}


def _instance_boxes(labels: np.ndarray, min_pixels: int = 40) -> dict[int, list[float]]:
    """The box of each instance of a label image (0: background) with at least ``min_pixels``."""
    from dvmcli.synth.dataset import mask_box

    masks = {int(v): labels == v for v in np.unique(labels) if v != 0}
    return {v: mask_box(m) for v, m in masks.items() if int(m.sum()) >= min_pixels}


def _shaken(rng: np.random.Generator, box, amount: float) -> np.ndarray:
    """``box`` with its centre moved by up to ``amount`` of its sides and each side scaled by up
    to exp(2 ``amount``): what a refined box looks like next to the true one."""
    b = np.asarray(box, np.float64)
    cx, cy, w, h = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b[2] - b[0], b[3] - b[1]
    cx += rng.uniform(-amount, amount) * w
    cy += rng.uniform(-amount, amount) * h
    w *= np.exp(rng.uniform(-amount, amount) * 2)
    h *= np.exp(rng.uniform(-amount, amount) * 2)
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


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
