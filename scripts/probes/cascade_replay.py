"""Replay the matcher cascade's stop and gate on the whole suite, from one run that records every stage.

    python scripts/probes/cascade_replay.py record OUT --suite ../shared/validation --suite data/suite
    python scripts/probes/cascade_replay.py replay OUT --suite ../shared/validation --suite data/suite \\
        [--stop 0.4 0.5 0.6 0.7 0.8] [--min-confidence none 0.05 0.1] [--markdown table.md] \\
        [--full-size OUT512 --recheck-small none 0.1 0.2]

``record`` runs the default estimator on every set with its cascade's second stage on every pair
(``CascadeGate(stop=2, ...)`` lets no rule skip it) and saves the results to ``OUT/<set>.jsonl``;
each result's ``rotation.evidence`` holds every stage's confidence and rotation. ``replay`` then
decides each pair again for every combination of the cascade's stop (``CascadeGate.stop``) and the
gate's ``min_confidence`` (the other gate rules as the default's), with the library's own rules
(:func:`dvmcli.rotation.matching.gate_decision`, :func:`~dvmcli.rotation.matching.cascade_pick`, the
fused threshold ``FusionConfig.matcher_confidence``), without running a network: per set the change
in mean error against the default's replay, a paired Wilcoxon p (pairs changed by more than 1e-3
deg; ``*`` under 0.05) and how often the second stage runs. The default's own replay gives the
default's errors exactly (the stages are deterministic for a given machine and thread count).
A second record made with ``record OUT512 --full-crops`` (every object cut at the full working
size) lets ``replay --full-size OUT512`` replay the small objects' second look too
(``CascadeGate.recheck_small``).
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np

from dvmcli.eval.metrics import rotation_error_deg
from dvmcli.rotation.fused import FusionConfig
from dvmcli.rotation.matching import (
    CASCADE_STOP,
    DEFAULT_INPUT_SIZE,
    DEFAULT_MAX_KEYPOINTS,
    GATE,
    CascadeGate,
    MatchStats,
    cascade_pick,
    gate_decision,
)

EVERY_STAGE = CascadeGate(
    stop=2.0, min_keypoint_share=0.0, min_crop_share=0.0, min_confidence=None, recheck_small=None
)


def record(out: Path, suites: list[Path], limit: int | None, full_crops: bool = False) -> None:
    """Every set's results with every cascade stage run, to ``out/<set>.jsonl``; ``full_crops``:
    every object cut at the full working size (the small objects' second look, recorded)."""
    from dvmcli.api import Estimator
    from dvmcli.eval.suite import find_sets, run_suite

    est = Estimator.from_pretrained()
    est.rotation.matcher.gate = EVERY_STAGE
    if full_crops:
        est.rotation.matcher.max_upsample = None
    for part in run_suite(est, find_sets(suites), limit, None, out):
        print(f"{part['name']}: {part['method']['mean_deg']:.2f} deg mean with every stage")


def _pairs(out: Path, suites: list[Path]) -> dict[str, list[dict]]:
    """Per set, per pair: the true angle, each stage's (confidence, error, keypoints) and crop share."""
    from dvmcli.eval.suite import find_sets
    from dvmcli.io.results import load_results

    sets = {}
    for s in find_sets(suites):
        path = out / f"{s.name}.jsonl"
        if not path.is_file():
            continue
        _, gts = s.rows()
        gt = {str(g["id"]): np.asarray(g["R_delta"], float) for g in gts}
        rows = []
        for r in load_results(path):
            if r.get("error") or str(r["id"]) not in gt:
                continue
            R = gt[str(r["id"])]
            ev = r["rotation"]["evidence"]
            stages = [
                {"conf": st["confidence"], "err": None if st.get("matrix") is None
                 else rotation_error_deg(np.asarray(st["matrix"]), R),
                 "stats": MatchStats(tuple(st["keypoints"]), st["matches"], st["inliers"], st["model"])}
                for st in ev["stages"]
            ]  # fmt: skip
            rows.append({"id": r["id"], "angle": rotation_error_deg(np.eye(3), R), "stages": stages,
                         "share": min(ev["crop_px"]) / DEFAULT_INPUT_SIZE})  # fmt: skip
        sets[s.name] = rows
    return sets


def _cascade(row: dict, gate: CascadeGate) -> tuple[dict, bool]:
    """The cascade's pick among ``row``'s recorded stages, and whether its second stage ran."""
    ran = []

    def runs():
        for i, st in enumerate(row["stages"]):
            ran.append(i)
            yield st
            if i + 1 < len(row["stages"]):
                go, _ = gate_decision(st["stats"], st["conf"], DEFAULT_MAX_KEYPOINTS, row["share"], gate)
                if not go:
                    return

    return cascade_pick(runs(), lambda st: st["conf"], gate.stop), len(ran) > 1


def replay_pair(
    row: dict, gate: CascadeGate, threshold: float, full: dict | None = None
) -> tuple[float, bool]:
    """The fused default's error on ``row`` under ``gate``, and whether a second stage or pass
    ran; ``full``: the same pair recorded with full-size crops, for the small objects' second look
    (``CascadeGate.recheck_small``; without it, no second look)."""
    best, more = _cascade(row, gate)
    recheck = gate.recheck_small
    if full is not None and recheck is not None and row["share"] < 1 and best["err"] is not None:
        if recheck <= best["conf"] < gate.stop:
            again, _ = _cascade(full, gate)
            more = True
            if again["conf"] > best["conf"]:
                best = again
    if best["err"] is None or best["conf"] < threshold:
        return row["angle"], more
    return best["err"], more


def replay(out: Path, suites: list[Path], stops: list[float], min_confs: list[float | None],
           markdown: Path | None, full_dir: Path | None = None,
           rechecks: tuple[float | None, ...] = (None,)) -> None:  # fmt: skip
    from dvmcli.eval.suite import SAME_DEG, _wilcoxon

    sets = _pairs(out, suites)
    if not sets:
        raise SystemExit(f"no recorded results in {out}: run the record step first")
    full = {n: {r["id"]: r for r in rows} for n, rows in _pairs(full_dir, suites).items()} if full_dir else {}

    def twin(n, r):
        return full.get(n, {}).get(r["id"])

    thr = FusionConfig().matcher_confidence
    base = {n: np.array([replay_pair(r, GATE, thr, twin(n, r))[0] for r in rows]) for n, rows in sets.items()}
    head = (
        ["stop", "min_confidence", "recheck_small"]
        + list(sets)
        + ["second stage or pass runs", "sum of changes"]
    )
    lines = []
    for stop, mc, rc in itertools.product(stops, min_confs, rechecks):
        gate = replace(GATE, stop=stop, min_confidence=mc, recheck_small=rc)
        cells, runs, total = [], 0, 0.0
        for n, rows in sets.items():
            res = [replay_pair(r, gate, thr, twin(n, r)) for r in rows]
            e = np.array([x[0] for x in res])
            runs += sum(x[1] for x in res)
            d = float(e.mean() - base[n].mean())
            total += d
            p = _wilcoxon(base[n], e) if np.any(np.abs(e - base[n]) > SAME_DEG) else 1.0
            cells.append(f"{d:+.2f}{'*' if p is not None and p < 0.05 else ''}")
        fmt = lambda v: "none" if v is None else f"{v:g}"  # noqa: E731
        lines.append([f"{stop:g}", fmt(mc), fmt(rc), *cells, str(runs), f"{total:+.2f}"])
    n_pairs = sum(len(r) for r in sets.values())
    print(f"change in mean error against the default's replay (stop {CASCADE_STOP}, min_confidence "
          f"{GATE.min_confidence}, recheck_small {GATE.recheck_small if full else 'not replayed'}), degrees; "
          f"{n_pairs} pairs; * Wilcoxon p < 0.05")  # fmt: skip
    print("default: " + ", ".join(f"{n} {v.mean():.2f}" for n, v in base.items()))
    md = "| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n"
    md += "".join("| " + " | ".join(x) + " |\n" for x in lines)
    print(md)
    if markdown:
        markdown.write_text(md)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="run every set with every cascade stage")
    rep = sub.add_parser("replay", help="replay stops and gates from the recorded results")
    for p in (rec, rep):
        p.add_argument("out", type=Path, help="folder of the recorded results (<set>.jsonl)")
        p.add_argument("--suite", type=Path, action="append", required=True, help="a suite folder (repeat)")
    rec.add_argument("--limit", type=int, default=None, help="the first N pairs of each set")
    rec.add_argument("--full-crops", action="store_true", help="every object at the full working size")
    rep.add_argument("--stop", type=float, nargs="+", default=[0.4, 0.5, 0.6, 0.7, 0.8])
    rep.add_argument("--min-confidence", nargs="+", default=["none", "0.05", "0.1"],
                     help="the gate's min_confidence values ('none': off)")  # fmt: skip
    rep.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    rep.add_argument(
        "--full-size",
        type=Path,
        default=None,
        help="a record of the same sets made with --full-crops: replays the small objects' second look",
    )
    rep.add_argument(
        "--recheck-small",
        nargs="+",
        default=None,
        help="CascadeGate.recheck_small values ('none': off); default: the default's with --full-size",
    )
    a = ap.parse_args()
    if a.cmd == "record":
        record(a.out, a.suite, a.limit, a.full_crops)
    else:
        num = lambda v: None if v.lower() == "none" else float(v)  # noqa: E731
        mcs = [num(v) for v in a.min_confidence]
        rcs = (
            [num(v) for v in a.recheck_small]
            if a.recheck_small
            else [GATE.recheck_small if a.full_size else None]
        )
        replay(a.out, a.suite, a.stop, mcs, a.markdown, a.full_size, tuple(rcs))


if __name__ == "__main__":
    main()
