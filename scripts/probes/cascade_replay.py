"""Replay the matcher cascade's stop and gate on the whole suite, from one run that records every stage.

    python scripts/probes/cascade_replay.py record OUT --suite ../shared/validation --suite data/suite
    python scripts/probes/cascade_replay.py replay OUT --suite ../shared/validation --suite data/suite \\
        [--stop 0.4 0.5 0.6 0.7 0.8] [--min-confidence none 0.05 0.1] [--markdown table.md]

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
"""

from __future__ import annotations

import argparse
import itertools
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

EVERY_STAGE = CascadeGate(stop=2.0, min_keypoint_share=0.0, min_crop_share=0.0, min_confidence=None)


def record(out: Path, suites: list[Path], limit: int | None) -> None:
    """Every set's results with every cascade stage run, to ``out/<set>.jsonl``."""
    from dvmcli.api import Estimator
    from dvmcli.eval.suite import find_sets, run_suite

    est = Estimator.from_pretrained()
    est.rotation.matcher.gate = EVERY_STAGE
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


def replay_pair(row: dict, gate: CascadeGate, threshold: float) -> tuple[float, bool]:
    """The fused default's error on ``row`` under ``gate``, and whether the second stage ran."""
    ran = []

    def runs():
        for i, st in enumerate(row["stages"]):
            ran.append(i)
            yield st
            if i + 1 < len(row["stages"]):
                go, _ = gate_decision(st["stats"], st["conf"], DEFAULT_MAX_KEYPOINTS, row["share"], gate)
                if not go:
                    return

    best = cascade_pick(runs(), lambda st: st["conf"], gate.stop)
    if best["err"] is None or best["conf"] < threshold:
        return row["angle"], len(ran) > 1
    return best["err"], len(ran) > 1


def replay(out: Path, suites: list[Path], stops: list[float], min_confs: list[float | None],
           markdown: Path | None) -> None:  # fmt: skip
    from dvmcli.eval.suite import SAME_DEG, _wilcoxon

    sets = _pairs(out, suites)
    if not sets:
        raise SystemExit(f"no recorded results in {out}: run the record step first")
    thr = FusionConfig().matcher_confidence
    base = {n: np.array([replay_pair(r, GATE, thr)[0] for r in rows]) for n, rows in sets.items()}
    head = ["stop", "min_confidence"] + list(sets) + ["second stage runs", "sum of changes"]
    lines = []
    for stop, mc in itertools.product(stops, min_confs):
        gate = CascadeGate(stop=stop, min_keypoint_share=GATE.min_keypoint_share,
                           min_crop_share=GATE.min_crop_share, min_confidence=mc)  # fmt: skip
        cells, runs, total = [], 0, 0.0
        for n, rows in sets.items():
            res = [replay_pair(r, gate, thr) for r in rows]
            e = np.array([x[0] for x in res])
            runs += sum(x[1] for x in res)
            d = float(e.mean() - base[n].mean())
            total += d
            p = _wilcoxon(base[n], e) if np.any(np.abs(e - base[n]) > SAME_DEG) else 1.0
            cells.append(f"{d:+.2f}{'*' if p is not None and p < 0.05 else ''}")
        lines.append([f"{stop:g}", "none" if mc is None else f"{mc:g}", *cells, str(runs), f"{total:+.2f}"])
    n_pairs = sum(len(r) for r in sets.values())
    print(f"change in mean error against the default's replay (stop {CASCADE_STOP}, min_confidence "
          f"{GATE.min_confidence}), degrees; {n_pairs} pairs; * Wilcoxon p < 0.05")  # fmt: skip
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
    rep.add_argument("--stop", type=float, nargs="+", default=[0.4, 0.5, 0.6, 0.7, 0.8])
    rep.add_argument("--min-confidence", nargs="+", default=["none", "0.05", "0.1"],
                     help="the gate's min_confidence values ('none': off)")  # fmt: skip
    rep.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    a = ap.parse_args()
    if a.cmd == "record":
        record(a.out, a.suite, a.limit)
    else:
        mcs = [None if v.lower() == "none" else float(v) for v in a.min_confidence]
        replay(a.out, a.suite, a.stop, mcs, a.markdown)


if __name__ == "__main__":
    main()
