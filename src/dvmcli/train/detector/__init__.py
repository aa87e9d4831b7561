"""Training the lite detector on `dvm synth --scenes` folders, one module per part it trains.

:func:`train_lite_detector` trains the parts in order, all on frozen XFeat maps, and
writes them into one safetensors file: the proposal head (:mod:`.proposals`), the
rankers (:mod:`.ranking`), the appearance head (:mod:`.appearance`), the target head
(:mod:`.target`), and the second stage's refinement head (:mod:`.refinement`),
verifier (:mod:`.verifier`) and score fusion (:mod:`.fusion`). The loop the heads
share is in :mod:`.common`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from dvmcli.detect.heads import ProposalHead, detector_parts
from dvmcli.detect.lite import LiteConfig, LiteDetector
from dvmcli.train.detector.appearance import appearance_pairs, train_appearance
from dvmcli.train.detector.common import _scenes, fit_logistic
from dvmcli.train.detector.fusion import collect_fusion_data, fit_fusion
from dvmcli.train.detector.proposals import cache_scene_inputs, centernet_targets, head_loss, train_head
from dvmcli.train.detector.ranking import collect_rank_data, fit_listwise, fit_rankers
from dvmcli.train.detector.refinement import refine_items, train_refine_head
from dvmcli.train.detector.target import target_pairs, train_target_head
from dvmcli.train.detector.verifier import train_verifier, verifier_items, verifier_loss

__all__ = [
    "appearance_pairs",
    "cache_scene_inputs",
    "centernet_targets",
    "collect_fusion_data",
    "collect_rank_data",
    "fit_fusion",
    "fit_listwise",
    "fit_logistic",
    "fit_rankers",
    "head_loss",
    "refine_items",
    "target_pairs",
    "train_appearance",
    "train_head",
    "train_lite_detector",
    "train_refine_head",
    "train_target_head",
    "train_verifier",
    "verifier_items",
    "verifier_loss",
]


def train_lite_detector(folders: list[Path], out: Path, steps: int = 5000, batch: int = 16,
                        lr: float = 2e-3, time_budget_s: float | None = None, rank_pairs: int = 1500,
                        seed: int = 0, init: str | None = None, cache: Path | None = None,
                        app_steps: int = 1500, app_pairs: int = 4000, target_steps: int = 3000,
                        target_pairs_n: int = 8000, rank_hidden: int = 16, refine_steps: int = 0,
                        refine_pairs: int = 8000, verify_steps: int = 0, verify_pairs: int = 30000,
                        working_size: int = 320, segment_proposals: int = 0,
                        progress=None) -> dict:  # fmt: skip
    """The lite detector's four parts on `dvm synth --scenes` folders, into one safetensors file.

    1. The proposal head: ``steps`` steps (0: the head of ``init``).
    2. The appearance head: ``app_steps`` steps on ``app_pairs`` scene pairs
       (0: the one of ``init``, if any).
    3. The target head: ``target_steps`` steps on ``target_pairs_n`` scene pairs, from the one of
       ``init`` if it has one (0 steps: that one kept); it reads the appearance head.
    4. The rankers, always refitted, on ``rank_pairs`` scene pairs: listwise networks with
       ``rank_hidden`` hidden units (0: logistic regressions).
    5. The second stage's refinement head: ``refine_steps`` steps on the ``refine_pairs`` scene
       pairs that follow the rank pairs (0: the one of ``init``, if any); then, where there is
       one, the fusion of the two stages' scores, refitted on the rank pairs.
    6. The second stage's verifier: ``verify_steps`` steps on the ``verify_pairs`` scene pairs
       that follow the rank pairs (0: the one of ``init``, if any); the fusion then weighs its
       cosine too.

    ``working_size``: the scenes' longer side for the heads, px (non-square scenes padded to
    square); the detectors built here to collect ranking and fusion data run at it too.
    ``segment_proposals``: the rankers and the fusion learn on pools with this many segment boxes
    (``LiteConfig.segment_proposals``; chosen by ``init``'s rankers for the rankers' data).
    ``cache``: a .pt file of the head's cached inputs to read (if it exists) or write; one made at
    another working size is refused.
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
    # Every part learns at exactly the working size (the cached views are at it), whatever the scene's size.
    cfg = LiteConfig(working_size=working_size, max_working_size=None, segment_proposals=segment_proposals)
    head, app, tgt, refiner, verifier, init_rankers = ProposalHead(), None, None, None, None, None
    if init is not None:
        init_state = load_state_dict(resolve_weights(init).path)
        head_state, app, tgt, init_rankers = detector_parts(init_state)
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
            if data["size"] != working_size:
                raise ValueError(
                    f"{cache}: inputs cached at {data['size']} px, not --working-size {working_size}"
                )
        else:
            data = cache_scene_inputs(folders, cache, size=working_size, seed=seed, progress=tick("cache"))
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
                    Path(f),
                    data["inputs"],
                    offset,
                    size=working_size,
                    limit=per,
                    progress=tick("appearance pairs"),
                )
            app, app_log = train_appearance(items, app_steps, seed=seed, progress=tick("appearance"),
                                            time_budget_s=time_budget_s)  # fmt: skip
        if target_steps > 0:
            frozen = LiteDetector(cfg, head=head, appearance=app)  # the heads given: no weights are read
            items = []
            per = max(1, target_pairs_n // len(folders))
            for f, offset in zip(folders, offsets, strict=True):
                items += target_pairs(frozen, Path(f), data["inputs"], offset, size=working_size, limit=per,
                                      progress=tick("target pairs"))  # fmt: skip
            if not items:
                raise ValueError("no scene pair shows its target: nothing to train the target head on")
            # From init's target head where it has one (fine-tuning), else from scratch.
            tgt, tgt_log = train_target_head(frozen, items, data["inputs"], target_steps, batch, lr,
                                             seed, progress=tick("target"), init=tgt,
                                             time_budget_s=time_budget_s)  # fmt: skip
        del data
    # init's rankers only choose the segment boxes that join the pools (none without segments).
    det = LiteDetector(cfg, head=head, appearance=app, target=tgt, ranker=init_rankers)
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
        det = LiteDetector(cfg, head=head, appearance=app, target=tgt, ranker=rankers)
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
        det = LiteDetector(cfg, head=head, appearance=app, target=tgt, ranker=rankers, refiner=refiner,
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
        "working_size": working_size,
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
