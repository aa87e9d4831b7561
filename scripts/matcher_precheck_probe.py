"""When the learned matchers can be skipped: mutual nearest neighbours counted, then replayed.

    python scripts/matcher_precheck_probe.py count PAIRS ROWS -o counts.jsonl [--threads 1]
    python scripts/matcher_precheck_probe.py replay --rows rows_a.jsonl ... --counts counts_a.jsonl ...
        [--first 0.8:40 0.8:50 0.8:60] [--second 0.7:5 0.7:10 0.7:15]

``ROWS`` are the rows of ``scripts/keypoint_budget_probe.py probe`` for the same pairs (what
LighterGlue and LightGlue answered, with their milliseconds). ``count`` makes each pair's crops
as the default does, extracts XFeat's points and keeps the best-scored ones its matcher sees
(768), and counts the mutual nearest neighbours of their descriptors at several cosine floors;
where the row has a second stage, the same for ALIKED-N16 (all 1,024 points).

``replay`` replays the fused default (the 768-point first stage at the crop's side, the cascade
stop, the gate as recorded, ALIKED's 1,024 points; the matcher's answer where at least
``FusionConfig.matcher_confidence`` confident, else the identity) with each stage's matcher
skipped where the count at ``COSINE`` is under ``N`` (``--first`` / ``--second COSINE:N``; a
skipped stage is 0 confident and costs its extraction only). Per set: mean error, median / mean
ms of the rotation stage, second-stage runs, and how many pairs each matcher was skipped on.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from rich.progress import track

FIRST_COSINES = (0.7, 0.8, 0.9)
SECOND_COSINES = (0.6, 0.7, 0.8)
FIRST, SECOND = "512_768", "512_1024"  # the default's variants in keypoint_budget_probe's rows


def _counts(f0, f1, cosines) -> dict[str, int]:
    from dvmcli.features.matchers import MutualNearestNeighbour

    return {f"{c:g}": len(MutualNearestNeighbour(ratio=1.0, min_similarity=c)(f0, f1)) for c in cosines}


def count(args: argparse.Namespace) -> None:
    from dvmcli.api import Estimator
    from dvmcli.io.images import load_image
    from dvmcli.io.pairs import read_pairs

    torch.set_num_threads(args.threads)
    rows = {r["id"]: r for r in map(json.loads, args.rows.read_text().splitlines())}
    specs = [s for _, s, _ in read_pairs(args.pairs) if not isinstance(s, Exception) and s.id in rows]
    est = Estimator.from_pretrained()
    m = est.rotation.matcher
    with args.output.open("w") as fh:
        for spec in track(specs, description=args.pairs.parent.name):
            ref, query = load_image(spec.ref), load_image(spec.query)
            rbox = spec.ref_bbox or (0, 0, ref.shape[1], ref.shape[0])
            qbox = spec.bbox or (0, 0, query.shape[1], query.shape[0])
            (rc, _), (qc, _) = est.crop(ref, rbox), est.crop(query, qbox)
            out = {"id": spec.id, "crop_px": [rc.shape[0], qc.shape[0]]}
            for i, (key, cosines) in enumerate((("first", FIRST_COSINES), ("second", SECOND_COSINES))):
                if i == 1 and SECOND not in (rows[spec.id].get("second") or {}):
                    break
                ex, _ = m.stage(i)
                k = m.match_keypoints[i]
                out[key] = _counts(ex(rc).strongest(k), ex(qc).strongest(k), cosines)
            fh.write(json.dumps(out) + "\n")


def _parse_rule(text: str) -> tuple[str, int] | None:
    if text == "off":
        return None
    cos, n = text.split(":")
    return f"{float(cos):g}", int(n)


def _replay_pair(row, counts, first_rule, second_rule, stop, threshold):
    """``(error_deg, ms, ran_second, skipped_first, skipped_second)`` of one pair."""

    def skipped(stage: str, rule) -> bool:
        return rule is not None and counts[stage][rule[0]] < rule[1]

    a = row["first"][FIRST]
    ms = sum(a["ms"].values())
    conf_a, skip_a = a["conf"], skipped("first", first_rule)
    if skip_a:
        conf_a, ms = 0.0, ms - a["ms"]["match"] - a["ms"]["solve"]
    pick, ran, skip_b = (conf_a, a["error_deg"]), False, False
    b = (row.get("second") or {}).get(SECOND)
    if conf_a < stop and b is not None:
        ran, ms = True, ms + sum(b["ms"].values())
        skip_b = skipped("second", second_rule)
        if skip_b:
            ms -= b["ms"]["match"] + b["ms"]["solve"]
        elif b["conf"] > conf_a:
            pick = (b["conf"], b["error_deg"])
    err = pick[1] if pick[0] >= threshold else row["identity_error_deg"]
    return err, ms, ran, skip_a, skip_b


def replay(args: argparse.Namespace) -> None:
    from dvmcli.rotation.fused import FusionConfig
    from dvmcli.rotation.matching import CASCADE_STOP

    if len(args.rows) != len(args.counts):
        raise SystemExit("give one --counts file per --rows file, in the same order")
    threshold = FusionConfig().matcher_confidence
    sets = {}
    for rp, cp in zip(args.rows, args.counts, strict=True):
        counts = {c["id"]: c for c in map(json.loads, cp.read_text().splitlines())}
        rows = [r for r in map(json.loads, rp.read_text().splitlines()) if r["id"] in counts]
        sets[rp.stem] = (rows, counts)
    rules = [("off", "off")] + [(f, "off") for f in args.first] + [(args.first[-1], s) for s in args.second]
    print("first, second rule | " + " | ".join(
        f"{s} ({len(r)}): mean error, median / mean ms, second runs, skipped" for s, (r, _) in sets.items()
    ))  # fmt: skip
    for fr, sr in rules:
        first_rule, second_rule = _parse_rule(fr), _parse_rule(sr)
        cells = []
        for rows, counts in sets.values():
            res = [_replay_pair(r, counts[r["id"]], first_rule, second_rule, CASCADE_STOP, threshold)
                   for r in rows]  # fmt: skip
            err, ms, ran, sa, sb = zip(*res, strict=True)
            timing = f"{np.median(ms):.0f} / {np.mean(ms):.0f}"
            cells.append(f"{np.mean(err):.2f}, {timing}, {sum(ran)}, {sum(sa)} + {sum(sb)}")
        print(f"{fr}, {sr} | " + " | ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("count")
    c.add_argument("pairs", type=Path)
    c.add_argument("rows", type=Path)
    c.add_argument("-o", "--output", type=Path, required=True)
    c.add_argument("--threads", type=int, default=1)
    r = sub.add_parser("replay")
    r.add_argument("--rows", nargs="+", type=Path, required=True)
    r.add_argument("--counts", nargs="+", type=Path, required=True)
    r.add_argument("--first", nargs="+", default=["0.8:40", "0.8:50", "0.8:60"])
    r.add_argument("--second", nargs="+", default=["0.7:5", "0.7:10", "0.7:15"])
    args = ap.parse_args()
    count(args) if args.cmd == "count" else replay(args)


if __name__ == "__main__":
    main()
