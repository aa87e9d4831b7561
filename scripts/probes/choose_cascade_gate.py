"""Replay rules that decide from the cascade's first stage whether its second runs.

    python scripts/probes/choose_cascade_gate.py probe_fox.jsonl probe_temple.jsonl ... [--json out.json]

Reads the rows of ``scripts/probes/cascade_probe.py`` (every stage run on every pair
the cascade does not stop at) and, for each rule, replays the fused default:
the cascade's pick among the stages that ran (``cascade_pick``), the matcher's
answer where that pick is at least ``FusionConfig.matcher_confidence``
confident, else the identity. Per file it prints how often the second stage
runs, its time (the probe's measured milliseconds), the rescues it loses (pairs
where the second stage's answer is the one the default reports now) and the
mean error, beside the rule that always runs it (the cascade before the gate).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dvmcli.rotation.fused import FusionConfig
from dvmcli.rotation.matching import (
    CASCADE_STOP,
    DEFAULT_INPUT_SIZE,
    DEFAULT_MAX_KEYPOINTS,
    GATE,
    MatchStats,
    cascade_pick,
    second_stage_can_help,
    working_size,
)

THRESHOLD = FusionConfig().matcher_confidence


def final(row: dict, run_second: bool) -> tuple[float, str]:
    """The fused default's error on ``row`` and which stage answered ("identity" if none)."""
    stages = row["stages"] if run_second else row["stages"][:1]
    pick = cascade_pick(stages, lambda s: s["conf"])
    if pick["conf"] >= THRESHOLD:
        return pick["error_deg"], pick["stage"]
    return row["identity_error_deg"], "identity"


def stage_ms(s: dict, reference_cached: bool = False) -> float:
    ms = s["ms"]
    return sum(v for k, v in ms.items() if not (reference_cached and k == "extract_ref"))


def _first(row: dict) -> tuple[MatchStats, float, int, float]:
    """The gate's inputs for ``row``: first-stage stats, confidence, keypoint budget and the
    smaller crop's share of the full size as the default sizes it (probe rows written before the
    probe cut crops as the default does were all 512 px)."""
    s = row["stages"][0]
    crop_px = min(working_size(side, DEFAULT_INPUT_SIZE) for side in row["crop_side_px"])
    stats = MatchStats(tuple(s["kp"]), s["matches"], s["inliers"], s["model"])
    return stats, s["conf"], DEFAULT_MAX_KEYPOINTS, crop_px / DEFAULT_INPUT_SIZE


RULES: dict[str, Callable[[dict], bool]] = {
    "always (before the gate)": lambda r: r["stages"][0]["conf"] < CASCADE_STOP,
    "never": lambda r: False,
    "the gate (GATE)": lambda r: second_stage_can_help(*_first(r)),
    "the gate, keypoints only": lambda r: second_stage_can_help(*_first(r)[:3], 1.0),
}
for n in (10, 20, 40, 60, 80, 120):
    RULES[f"first-stage matches >= {n}"] = lambda r, n=n: (
        r["stages"][0]["conf"] < CASCADE_STOP and r["stages"][0]["matches"] >= n
    )
for n in (8, 12, 16, 24, 32):
    RULES[f"first-stage inliers >= {n}"] = lambda r, n=n: (
        r["stages"][0]["conf"] < CASCADE_STOP and r["stages"][0]["inliers"] >= n
    )
for share in (0.5, 0.8, 0.9):
    RULES[f"keypoint share >= {share}"] = lambda r, share=share: (
        r["stages"][0]["conf"] < CASCADE_STOP and min(r["stages"][0]["kp"]) >= share * DEFAULT_MAX_KEYPOINTS
    )
for n in (40, 60, 80, 100, 120, 150):
    # XFeat's mutual neighbours at its pre-check's cosine (probe rows that record them)
    RULES[f"first-stage mutual >= {n}"] = lambda r, n=n: (
        r["stages"][0]["conf"] < CASCADE_STOP and (r["stages"][0].get("mutual") or 0) >= n
    )
for c in (0.01, 0.02, 0.05, 0.1, 0.2):
    RULES[f"first-stage confidence >= {c}"] = lambda r, c=c: CASCADE_STOP > r["stages"][0]["conf"] >= c


def replay(rows: list[dict], rule: Callable[[dict], bool]) -> dict:
    errs, ran, ms, lost, lost_good = [], 0, [], 0, 0
    for r in rows:
        run = rule(r) and len(r["stages"]) > 1
        e, src = final(r, run)
        errs.append(e)
        ran += run
        ms.append(stage_ms(r["stages"][0]) + (stage_ms(r["stages"][1]) if run else 0.0))
        e_all, src_all = final(r, True)
        if src_all != r["stages"][0]["stage"] and src_all != "identity" and not run:
            lost += 1
            lost_good += e_all < 15
    return {"pairs": len(rows), "second_runs": ran, "rotation_ms_median": float(np.median(ms)),
            "rotation_ms_mean": float(np.mean(ms)), "rescues_lost": lost, "good_rescues_lost": lost_good,
            "mean_deg": float(np.mean(errs))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("probes", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    sets = {p.stem.removeprefix("probe_"): [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
            for p in args.probes}  # fmt: skip
    print(f"gate: {GATE}")
    out = {}
    for name, rule in RULES.items():
        out[name] = {s: replay(rows, rule) for s, rows in sets.items()}
        cells = [f"{s} {v['mean_deg']:.2f} deg, {v['second_runs']}/{v['pairs']} runs, "
                 f"lost {v['rescues_lost']} ({v['good_rescues_lost']} <15), {v['rotation_ms_median']:.0f} / "
                 f"{v['rotation_ms_mean']:.0f} ms"
                 for s, v in out[name].items()]  # fmt: skip
        print(f"{name:34s} | " + " | ".join(cells))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
