"""Distinct matches as a witness for skipping the learned matchers: counted, then replayed.

    python scripts/distinct_match_probe.py count PAIRS PROBE -o counts.jsonl [--threads 2]
    python scripts/distinct_match_probe.py replay --probes probe_a.jsonl ... --counts counts_a.jsonl ...
        [--first 0.8/0.95:25 0.8/0.95:30] [--second 0.6/0.9:10]
    python scripts/distinct_match_probe.py replay-easy --rows rows_a.jsonl ... --counts counts_a.jsonl ...
        [--easy 150 120 100]

``PROBE`` holds the rows of ``scripts/cascade_probe.py`` for the same pairs (what LighterGlue and
LightGlue answered on every pair, their milliseconds). ``count`` makes each pair's crops as the
default does, keeps the points each matcher sees (XFeat's best 768, ALIKED-N16's 1,024) and
counts their mutual nearest neighbours at several cosine floors, each with and without Lowe's
ratio test (the nearest clearly nearer than the second nearest): XFeat on every pair, ALIKED
where the row has a second stage.

``replay`` replays the fused default (the cascade stop, the gate, the matcher's answer where at
least ``FusionConfig.matcher_confidence`` confident, else the identity) with each stage's
pre-check as the default has it and, on top, the matcher skipped where the count at
``COSINE/RATIO`` is under ``N`` (``--first`` for XFeat's LighterGlue, ``--second`` for ALIKED's
LightGlue). A skipped first stage is 0 confident, so the gate may send the pair on to the
second. Per set: mean error, median / mean ms of the rotation stage (the probe's), how often each
matcher ran, and pairs whose skip needs a second stage the probe did not run (counted as the
identity).

``replay-easy`` replays the default's easy-pair rule (LighterGlue on XFeat's 512 best points)
extended to pairs with at least ``--easy`` distinct matches, on the rows of
``scripts/keypoint_budget_probe.py probe`` (which hold the 768- and 512-point answers).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from rich.progress import track

COSINES = (0.6, 0.7, 0.75, 0.8, 0.85)
RATIOS = (1.0, 0.95, 0.9, 0.85, 0.8)


def _key(cos: float, ratio: float) -> str:
    return f"{cos:g}/{ratio:g}"


def _counts(f0, f1) -> dict[str, int]:
    from dvmcli.features.matchers import mutual_neighbours

    floors = [(c, r) for c in COSINES for r in RATIOS]
    return {_key(*fl): len(m) for fl, m in zip(floors, mutual_neighbours(f0, f1, floors), strict=True)}


def count(args: argparse.Namespace) -> None:
    from dvmcli.api import Estimator
    from dvmcli.io.pairs import read_pairs
    from dvmcli.rotation import RotationEstimate

    torch.set_num_threads(args.threads)
    probe = {r["id"]: r for r in map(json.loads, args.probe.read_text().splitlines())}
    specs = [s for _, s, _ in read_pairs(args.pairs) if not isinstance(s, Exception) and s.id in probe]
    est = Estimator.from_pretrained(rotation="matching")
    m = est.rotation
    seen: list[dict] = []

    class Counter:
        """Stands in for the rotation stage: counts on the crops the default makes."""

        name, input_size, weights_name, sha256 = m.name, m.input_size, m.weights_name, m.sha256
        crop_size = staticmethod(m.crop_size)

        def __call__(self, rc, qc, K_ref, K_query):
            out = {}
            for i, key in enumerate(("first", "second")):
                if i == 1 and len(probe[seen[-1]["id"]]["stages"]) < 2:
                    break
                ex, _ = m.stage(i)
                k = m.match_keypoints[i]
                out[key] = _counts(m._extract(ex, rc).strongest(k), m._extract(ex, qc).strongest(k))
            seen[-1].update(out)
            return RotationEstimate(np.eye(3), 0.0, ())

    est.rotation = Counter()
    with args.output.open("w") as fh:
        for s in track(specs, description=args.pairs.parent.name):
            seen.append({"id": s.id})
            est(s.ref, s.query, prompt=s.prompt, K=s.K, K_ref=s.K_ref, bbox=s.bbox, ref_bbox=s.ref_bbox,
                id=s.id)  # fmt: skip
            fh.write(json.dumps(seen[-1]) + "\n")


def _parse_rule(text: str) -> tuple[str, int] | None:
    if text == "off":
        return None
    floor, n = text.split(":")
    cos, ratio = floor.split("/")
    return _key(float(cos), float(ratio)), int(n)


def _replay_pair(row, counts, first_rule, second_rule, threshold) -> tuple[float, float, bool, bool, bool]:
    """``(error_deg, ms, ran_first_matcher, ran_second_matcher, unknown)`` of one pair."""
    from dvmcli.rotation.matching import (
        _PRECHECK,
        DEFAULT_INPUT_SIZE,
        DEFAULT_MAX_KEYPOINTS,
        MatchStats,
        cascade_pick,
        second_stage_can_help,
        working_size,
    )

    def runs(stage: str, rule, default) -> bool:
        c = counts[stage]
        ok = c[_key(default.min_similarity, 1.0)] >= default.min_matches
        return ok and (rule is None or c[rule[0]] >= rule[1])

    x = dict(row["stages"][0])
    ms = x["ms"]["extract_ref"] + x["ms"]["extract_query"]
    ran_x = runs("first", first_rule, _PRECHECK["xfeat"])
    if ran_x:
        ms += x["ms"]["match"] + x["ms"]["solve"]
    else:
        x["conf"] = 0.0
    stages, ran_a, unknown = [x], False, False
    stats = MatchStats(tuple(x["kp"]), x["matches"], x["inliers"], x["model"])
    share = min(working_size(side, DEFAULT_INPUT_SIZE) for side in row["crop_side_px"]) / DEFAULT_INPUT_SIZE
    if second_stage_can_help(stats, x["conf"], DEFAULT_MAX_KEYPOINTS, share):
        if len(row["stages"]) > 1 and "second" in counts:
            a = dict(row["stages"][1])
            ms += a["ms"]["extract_ref"] + a["ms"]["extract_query"]
            ran_a = runs("second", second_rule, _PRECHECK["aliked-n16"])
            if ran_a:
                ms += a["ms"]["match"] + a["ms"]["solve"]
            else:
                a["conf"] = 0.0
            stages.append(a)
        else:
            unknown = True  # the probe stopped at a confident first stage that this rule skipped
    pick = cascade_pick(stages, lambda s: s["conf"])
    err = pick["error_deg"] if pick["conf"] >= threshold else row["identity_error_deg"]
    return err, ms, ran_x, ran_a, unknown


def replay(args: argparse.Namespace) -> None:
    from dvmcli.rotation.fused import FusionConfig

    if len(args.probes) != len(args.counts):
        raise SystemExit("give one --counts file per --probes file, in the same order")
    threshold = FusionConfig().matcher_confidence
    sets = {}
    for pp, cp in zip(args.probes, args.counts, strict=True):
        counts = {c["id"]: c for c in map(json.loads, cp.read_text().splitlines())}
        rows = [r for r in map(json.loads, pp.read_text().splitlines()) if r["id"] in counts]
        sets[pp.stem.removeprefix("probe_")] = (rows, counts)
    rules = [("off", "off")] + [(f, "off") for f in args.first] + [("off", s) for s in args.second]
    rules += [(f, s) for f in args.first for s in args.second]
    print("per set: mean error; median / mean ms; LighterGlue / LightGlue runs; unknown")
    print("first, second rule | " + " | ".join(f"{s} ({len(r)})" for s, (r, _) in sets.items()))
    for fr, sr in rules:
        first_rule, second_rule = _parse_rule(fr), _parse_rule(sr)
        cells = []
        for rows, counts in sets.values():
            res = [_replay_pair(r, counts[r["id"]], first_rule, second_rule, threshold) for r in rows]
            err, ms, rx, ra, unk = zip(*res, strict=True)
            timing = f"{np.median(ms):.0f} / {np.mean(ms):.0f}"
            cells.append(f"{np.mean(err):.2f}; {timing}; {sum(rx)} / {sum(ra)}; {sum(unk)}")
        print(f"{fr}, {sr} | " + " | ".join(cells))


def replay_easy(args: argparse.Namespace) -> None:
    """Easy pairs (LighterGlue on 512 points) also where distinct matches are many, replayed on
    ``scripts/keypoint_budget_probe.py`` rows (their 512 px crops, 768- and 512-point first
    stages, the second stage) with this script's counts for the same pairs."""
    from dvmcli.rotation.fused import FusionConfig
    from dvmcli.rotation.matching import _PRECHECK, CASCADE_STOP, cascade_pick

    threshold, first, second = FusionConfig().matcher_confidence, _PRECHECK["xfeat"], _PRECHECK["aliked-n16"]

    def pair(row, c, easy_distinct) -> tuple[float, float, bool]:
        mutual, distinct = (c["first"][_key(*fl)] for fl in first.floors)
        if mutual < first.min_matches or distinct < first.min_distinct:
            x, ms, easy = {"conf": 0.0, "error_deg": 0.0}, row["first"]["512_768"]["ms"]["extract"], False
        else:
            easy = mutual >= first.easy_matches or (easy_distinct is not None and distinct >= easy_distinct)
            x = row["first"]["512_512" if easy else "512_768"]
            ms = sum(x["ms"].values())
        stages = [x]
        b = (row.get("second") or {}).get("512_1024")
        if x["conf"] < CASCADE_STOP and b is not None:
            b, ms = dict(b), ms + b["ms"]["extract"]
            n = [c.get("second", {}).get(_key(*fl), 0) for fl in second.floors]
            if n[0] < second.min_matches or n[1] < second.min_distinct:
                b["conf"] = 0.0
            else:
                ms += b["ms"]["match"] + b["ms"]["solve"]
            stages.append(b)
        pick = cascade_pick(stages, lambda st: st["conf"])
        return (pick["error_deg"] if pick["conf"] >= threshold else row["identity_error_deg"]), ms, easy

    sets = {}
    for rp, cp in zip(args.rows, args.counts, strict=True):
        counts = {c["id"]: c for c in map(json.loads, cp.read_text().splitlines())}
        rows = [r for r in map(json.loads, rp.read_text().splitlines()) if r["id"] in counts]
        sets[rp.stem] = (rows, counts)
    print("per set: mean error; median ms (the rows' own, one thread); easy pairs")
    print("easy where distinct >= | " + " | ".join(f"{s} ({len(r)})" for s, (r, _) in sets.items()))
    for d in [None, *args.easy]:
        cells = []
        for rows, counts in sets.values():
            err, ms, easy = zip(*(pair(r, counts[r["id"]], d) for r in rows), strict=True)
            cells.append(f"{np.mean(err):.2f}; {np.median(ms):.0f}; {sum(easy)}")
        print(f"{'never' if d is None else d} | " + " | ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("count")
    c.add_argument("pairs", type=Path)
    c.add_argument("probe", type=Path)
    c.add_argument("-o", "--output", type=Path, required=True)
    c.add_argument("--threads", type=int, default=2)
    r = sub.add_parser("replay")
    r.add_argument("--probes", nargs="+", type=Path, required=True)
    r.add_argument("--counts", nargs="+", type=Path, required=True)
    r.add_argument("--first", nargs="+", default=["0.8/0.95:25", "0.8/0.95:30", "0.7/0.95:40"])
    r.add_argument("--second", nargs="+", default=["0.6/0.9:10", "0.6/0.9:12", "0.7/0.9:8"])
    e = sub.add_parser("replay-easy")
    e.add_argument("--rows", nargs="+", type=Path, required=True)
    e.add_argument("--counts", nargs="+", type=Path, required=True)
    e.add_argument("--easy", nargs="+", type=int, default=[200, 150, 120, 100, 80])
    args = ap.parse_args()
    {"count": count, "replay": replay, "replay-easy": replay_easy}[args.cmd](args)


if __name__ == "__main__":
    main()
