"""Profile the default rotation stage step by step on the pairs of a pairs file.

    python benchmarks/profile_default.py PAIRS [PAIRS ...] [--limit 40] [--threads 2]

For each pair (its boxes; the whole images where it has none) it times, in
milliseconds: the two crops (cut and resize, at the size the default chooses
for each object), XFeat on each crop, the mutual-neighbour count of a stage's
``MatcherPrecheck`` (the default's decides only how many points LighterGlue
sees on an easy pair; a check given a floor may also skip the matcher),
LighterGlue, the two-view solver, the gate, and, where the gate lets it run,
ALIKED-N16, LightGlue and the solver again; the fused decision last. Every
step runs on every pair, so a matcher is also timed where a check would skip
it and the second stage where the gate does (their shares of the pairs are
given). Prints the
median of each step per file, and what the default's rotation stage costs (the
sum of the steps it would run).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from dvmcli.api import Estimator
from dvmcli.io.images import load_image
from dvmcli.io.pairs import read_pairs
from dvmcli.rotation.matching import MatchStats, matching_confidence, second_stage_can_help
from dvmcli.rotation.two_view import solve_rotation


def clock(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, 1e3 * (time.perf_counter() - t0)


def profile_pair(est: Estimator, spec) -> dict:
    m = est.rotation.matcher
    ref, query = load_image(spec.ref), load_image(spec.query)
    rbox = spec.ref_bbox or (0, 0, ref.shape[1], ref.shape[0])
    qbox = spec.bbox or (0, 0, query.shape[1], query.shape[0])
    K = np.asarray(spec.K) if spec.K is not None else None
    K_ref = np.asarray(spec.K_ref) if spec.K_ref is not None else K
    ms: dict[str, float] = {}
    (rc, rp), ms["crop_ref"] = clock(est.crop, ref, rbox)
    (qc, qp), ms["crop_query"] = clock(est.crop, query, qbox)
    Kr, Kq = rp.crop_K(K_ref), qp.crop_K(K)
    runs, skipped = [], []
    for i, tag in enumerate(("xfeat", "aliked")):
        ex, mt = m.stage(i)
        f0, ms[f"{tag}_ref"] = clock(ex, rc)
        f1, ms[f"{tag}_query"] = clock(ex, qc)
        n_kp = (len(f0), len(f1))
        f0, f1 = f0.strongest(m.match_keypoints[i]), f1.strongest(m.match_keypoints[i])
        checked, ms[f"{tag}_precheck"] = clock(m.mutual_check, i, f0, f1)
        verdict = None if checked is None else checked[1]
        skipped.append(verdict == "skip")
        f0, f1 = m.matcher_points(i, f0, f1, verdict)  # an easy pair: the matcher sees fewer points
        # The matcher and solver are timed on every pair; the default skips them where the check says.
        mm, ms[f"{tag}_match"] = clock(mt, f0, f1)
        p0, p1 = f0.keypoints[mm.idx0], f1.keypoints[mm.idx1]
        sol, ms[f"{tag}_solve"] = clock(solve_rotation, p0, p1, Kr, Kq, m.solver, m.threshold_px, m.seed)
        conf = 0.0 if sol is None or skipped[-1] else matching_confidence(sol.n_inliers, len(mm))
        runs.append((MatchStats(n_kp, len(mm), 0 if sol is None else sol.n_inliers,
                                "none" if sol is None else sol.model), conf))  # fmt: skip
    st, conf0 = runs[0]
    share = min(rc.shape[0], qc.shape[0]) / m.input_size  # the gate reads the crops' share of the full size
    gate, ms["gate"] = clock(second_stage_can_help, st, conf0, m.max_keypoints, share)

    def stage_ms(tag: str, skip: bool) -> float:
        return sum(
            v for k, v in ms.items() if k.startswith(tag) and not (skip and k.endswith(("match", "solve")))
        )

    first = ms["crop_ref"] + ms["crop_query"] + stage_ms("xfeat", skipped[0])
    second = stage_ms("aliked", skipped[1])
    return {"ms": ms, "gate": bool(gate), "default_ms": first + ms["gate"] + (second if gate else 0.0),
            "sizes": (rc.shape[0], qc.shape[0]), "skipped": skipped[0]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", type=Path)
    ap.add_argument("--limit", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    from dvmcli.runtime import tune_allocator

    tune_allocator()  # as the CLI runs
    torch.set_num_threads(args.threads)
    est = Estimator.from_pretrained()
    est.rotation.matcher.stage(1)  # built before timing
    for path in args.pairs:
        specs = [s for _, s, _ in read_pairs(path) if not isinstance(s, Exception)][: args.limit]
        profile_pair(est, specs[0])  # warm-up: first calls prepare kernels
        rows = []
        for s in specs:
            est.rotation.clear_cache()
            rows.append(profile_pair(est, s))
        steps = rows[0]["ms"].keys()
        med = {k: float(np.median([r["ms"][k] for r in rows])) for k in steps}
        gate = np.mean([r["gate"] for r in rows])
        skip = np.mean([r["skipped"] for r in rows])
        crop = int(np.median([min(r["sizes"]) for r in rows]))
        total = [r["default_ms"] for r in rows]
        print(f"{path} ({len(rows)} pairs, crops {crop} px median, LighterGlue skipped on {skip:.0%}, "
              f"second stage run on {gate:.0%}): "
              f"the default's rotation stage median {np.median(total):.1f} ms, "
              f"mean {np.mean(total):.1f}")  # fmt: skip
        print("  " + ", ".join(f"{k} {v:.1f}" for k, v in med.items()))


if __name__ == "__main__":
    main()
