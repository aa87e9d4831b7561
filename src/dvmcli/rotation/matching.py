"""The `matching` rotation backend: local features, a matcher and a robust two-view solver.

Features come from :mod:`dvmcli.features` (``xfeat`` + LighterGlue by
default; ``sift`` is the classical baseline); the rotation from
:func:`dvmcli.rotation.two_view.solve_rotation` (essential matrix or pure
rotation). The confidence is a logistic function of the inlier count and
share, fitted where the errors are known (:data:`CONFIDENCE_FIT`).
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TypeVar

import cv2
import numpy as np

from dvmcli.rotation.base import ROTATIONS, RotationEstimate
from dvmcli.rotation.two_view import solve_rotation
from dvmcli.sizes import DEFAULT_INPUT_SIZE, DEFAULT_MAX_UPSAMPLE, working_size

__all__ = [
    "CONFIDENCE_FIT",
    "DEFAULT_FEATURES",
    "GATE",
    "CascadeGate",
    "FeatureMatching",
    "MatchStats",
    "MatcherPrecheck",
    "cascade_pick",
    "gate_decision",
    "gate_reason",
    "matching_confidence",
    "second_stage_can_help",
    "working_size",
]

T = TypeVar("T")

DEFAULT_FEATURES = "xfeat,aliked-n16"  # fast XFeat first; ALIKED where XFeat is not confident
# Crop side per extractor: learned features see small objects better upsampled;
# SIFT keeps the classical baseline's 384.
_INPUT_SIZE = {"sift": 384}
DEFAULT_MAX_KEYPOINTS = 1024  # extracted per crop; the cascade's gate reads how many a crop has
# Of those, each extractor's matcher sees only its best-scored this many per crop (extractors
# not listed: all). LighterGlue's cost grows ~quadratically with its points (median on the temple
# pairs at 512 px, one thread: 1,024 points 234 ms, 768 152, 512 86), and XFeat's 768 best matched
# as well as all 1,024 on the validation sets (`scripts/probes/keypoint_budget_probe.py`;
# docs/experiments/cascade.md).
# ALIKED keeps all of its 1,024: with its 512 best its second-stage answers lost 1.1 deg on temple.
_MATCH_KEYPOINTS = {"xfeat": 768}


@dataclass(frozen=True)
class MatcherPrecheck:
    """When a learned matcher is not run, or runs on fewer points: where plain mutual nearest
    neighbours of the same descriptors are too few, its answer would not have been trusted
    either; where they are many, the pair is easy and its best points match it as well."""

    min_similarity: float  # cosine floor of a mutual nearest neighbour
    min_matches: int  # fewer such mutual matches between the points the matcher would see: skip it
    easy_matches: int | None = None  # at least this many: the matcher sees only ...
    easy_keypoints: int | None = None  # ... the best-scored this many points per crop (None: no such rule)
    # A second witness, of distinct matches: mutual neighbours at the cosine floor
    # ``distinct_similarity`` whose nearest is clearly nearer than the second nearest (Lowe's
    # ``distinct_ratio`` on distances). Fewer than ``min_distinct``: skip as well
    # (``distinct_similarity`` None: no such rule).
    distinct_similarity: float | None = None
    distinct_ratio: float = 1.0
    min_distinct: int = 0

    @property
    def floors(self) -> list[tuple[float, float]]:
        """The ``(cosine floor, ratio)`` of each count :meth:`verdict` reads, in its order."""
        first = [(self.min_similarity, 1.0)]
        if self.distinct_similarity is None:
            return first
        return first + [(self.distinct_similarity, self.distinct_ratio)]

    def verdict(self, n_mutual: int, n_distinct: int | None = None) -> str:
        """What the matcher does at ``n_mutual`` mutual matches (and ``n_distinct`` distinct ones,
        where the rule has them): "skip" (not run), "easy" (runs on ``easy_keypoints`` a crop) or
        "run"."""
        if n_mutual < self.min_matches:
            return "skip"
        if self.distinct_similarity is not None and n_distinct is not None and n_distinct < self.min_distinct:
            return "skip"
        if None not in (self.easy_keypoints, self.easy_matches) and n_mutual >= self.easy_matches:
            return "easy"
        return "run"


# Per extractor (not listed: never checked). The learned matchers are never skipped: counts of
# plain mutual nearest neighbours (XFeat under 50 at cosine 0.8, ALIKED under 10 at 0.7) and of
# distinct ones (Lowe's ratio) once skipped LighterGlue and LightGlue where they "would not have
# been trusted", chosen where they lost nothing on fox, temple and co3d-apple. On the whole suite
# (`dvm eval --suite`, docs/results.md "The suite") they lost confident, correct answers: ALIKED's
# mutual neighbours at 0.7 were 0-9 on pairs where LightGlue answered within 1.5-8 deg (bottle01
# lost six such answers, 5.2 deg of its mean; minicar three, 1.6 deg). Only the easy-pair rule
# stays: where XFeat's 768 best points have at least 250 mutual neighbours at cosine 0.8 (most of
# temple's pairs), LighterGlue sees the 512 best, the same answers at about half its cost; on the
# suite no pair flipped with it and every set's mean moved by at most 0.17 deg.
_PRECHECK = {
    "xfeat": MatcherPrecheck(0.8, 0, easy_matches=250, easy_keypoints=512),
}

# P(error < 15 deg) = sigmoid(a * log(1 + inliers) + b * inlier_share + c): a logistic
# regression on the synth validation split (1,000 pairs of train-split objects at 128
# and 256 px, 22 of them matched within 15 deg; `scripts/probes/calibrate_matching.py`).
# At 0.5 it kept 5 pairs, 4 of them within 15 deg.
CONFIDENCE_FIT = {"a": 2.44, "b": 3.12, "c": -12.31}


FEATURE_CACHE = 4  # features of this many of the latest crops are kept (per extractor)
# A cascade stops at the first extractor this confident (P(error < 15 deg)). Replayed on the
# suite from runs that record every stage (scripts/probes/cascade_replay.py), stopping at 0.7
# instead of 0.4 lowered the mean error on eight of its eleven sets and left two as they were
# (fox -1.7 deg, co3d-apple -1.5, synth textured large -0.9; spaceship +0.05): between 0.4 and
# 0.7 XFeat's answers are often a few degrees off where ALIKED's are closer, and its confidence
# says so. At 0.8 spaceship lost 0.7 deg (ALIKED answers at confidence 1.0 that were 13-22 deg
# off). With XFeat's 768 points its confidence reads lower than with 1,024 (fewer inliers for
# the same answer).
CASCADE_STOP = 0.7


def cascade_pick(results: Iterable[T], confidence: Callable[[T], float], stop: float = CASCADE_STOP) -> T:
    """A cascade's answer: the first result at least ``stop`` confident (default
    :data:`CASCADE_STOP`), else the most confident (the earliest on ties). ``results`` is
    consumed lazily, so the stages after the one that stops are never run."""
    best = None
    for cur in results:
        if best is None or confidence(cur) > confidence(best):
            best = cur
        if confidence(best) >= stop:
            break
    return best


@dataclass(frozen=True)
class MatchStats:
    """What the matcher and solver saw for one pair (for calibration and reports)."""

    keypoints: tuple[int, int]  # keypoints in the reference and query crops
    matches: int  # tentative matches
    inliers: int  # inliers of the chosen model
    model: str  # "essential", "rotation", "none", or "precheck" (the matcher was skipped: MatcherPrecheck)


@dataclass(frozen=True)
class CascadeGate:
    """When a cascade's later stage may run, judged from the stage before it.

    A later stage costs several times the first (ALIKED + LightGlue: about 2 s a
    pair on one thread, XFeat + LighterGlue 0.3 s), so it runs only where the
    first stage's evidence says it can change the answer. Chosen with
    ``scripts/probes/cascade_probe.py`` and ``scripts/probes/choose_cascade_gate.py`` (the
    numbers are in docs/experiments/cascade.md).
    """

    # The cascade ends at the first stage at least this confident (above 1: every stage runs
    # that the rules below let run; scripts/probes/cascade_replay.py records so).
    stop: float = CASCADE_STOP
    # The first extractor filled at least this share of its keypoint budget on both crops.
    # Fewer keypoints mean too little texture (plain, weakly textured or tiny objects):
    # there the second extractor found no answer either, while every answer it added on
    # the real photo sets came where the first one had filled its budget.
    min_keypoint_share: float = 1.0
    # ... and both crops are at least this share of the full working size. Crops are sized by
    # their object (FeatureMatching.crop_size), so a smaller crop is an object too small to
    # show the detail the second extractor needs (at 512 px and 4x: under 128 image px).
    min_crop_share: float = 1.0
    # ... and on such crops, fewer keypoints than the first rule asks do not stop it where the
    # first extractor found an answer at least this confident (None: they always do): a weak answer
    # on a weakly textured object is texture that the second extractor can confirm or correct,
    # while plain objects give XFeat nothing (confidence under 0.05 on nearly every plain pair), so
    # they stay cheap. Replayed on the suite (at the stop of 0.7): synth textured large -1.4 deg
    # mean (p 0.19; 7 pairs better, 3 worse by over 1 deg), plain large -0.2, the real sets the
    # same (their crops are textured). Letting it also override the crop rule changed synth textured
    # small by -0.3 (p 0.86, 8 better and 8 worse) for 2.6x its batch time.
    min_confidence: float | None = 0.1
    # A small object's crops (under the full working size) whose best answer is at least this
    # confident but under ``stop`` are matched again, cascade and all, enlarged to the full working
    # size, and the more confident pass answers (None: never). Unsure answers there are texture
    # seen too coarsely: replayed on the suite (both passes recorded), synth textured small -1.9 deg
    # mean (p 0.002) re-matching 32 of its 120 pairs; no other set has such pairs.
    recheck_small: float | None = 0.1


GATE = CascadeGate()


def gate_decision(
    stats: MatchStats, confidence: float, budget: int, crop_share: float, gate: CascadeGate = GATE
) -> tuple[bool, str]:
    """Whether a cascade's next stage may run after a stage that saw ``stats`` with
    ``confidence``, and why, in words (the result's ``rotation.evidence.gate``)."""
    if confidence >= gate.stop:
        return False, f"confident: {confidence:.2f} >= {gate.stop:g}"
    if crop_share < gate.min_crop_share:
        return False, f"small object: crop {crop_share:.2f} of the working size < {gate.min_crop_share:g}"
    need = gate.min_keypoint_share * budget
    if min(stats.keypoints) >= need:
        return True, "unsure, textured and large enough"
    if gate.min_confidence is not None and confidence >= gate.min_confidence:
        return True, f"unsure, large enough, an answer to check: {confidence:.2f} >= {gate.min_confidence:g}"
    return False, f"little texture: {min(stats.keypoints)} keypoints in a crop < {need:g}"


def gate_reason(
    stats: MatchStats, confidence: float, budget: int, crop_share: float, gate: CascadeGate = GATE
) -> str | None:
    """Why a cascade's next stage may not run after a stage that saw ``stats`` with
    ``confidence``, in words; None where it may run (:func:`gate_decision`)."""
    runs, why = gate_decision(stats, confidence, budget, crop_share, gate)
    return None if runs else why


def second_stage_can_help(
    stats: MatchStats, confidence: float, budget: int, crop_share: float, gate: CascadeGate = GATE
) -> bool:
    """Whether a cascade's next stage may run after a stage that saw ``stats`` with ``confidence``.

    ``budget`` is that stage's keypoint budget per crop; ``crop_share`` the smaller crop's
    side over the full working size. A stage at least ``gate.stop`` confident ends
    the cascade anyway.
    """
    return gate_reason(stats, confidence, budget, crop_share, gate) is None


def matching_confidence(inliers: int, matches: int, fit: dict | None = None) -> float:
    """Calibrated P(error < 15 deg) from the inlier count and share, in [0, 1]."""
    fit = fit or CONFIDENCE_FIT
    if inliers <= 0 or matches <= 0:
        return 0.0
    z = fit["a"] * math.log1p(inliers) + fit["b"] * (inliers / matches) + fit["c"]
    return 1.0 / (1.0 + math.exp(-z))


@ROTATIONS.register("matching")
class FeatureMatching:
    """Local features + matcher (default xfeat + LighterGlue), essential matrix or pure rotation."""

    name = "matching"
    accepts = frozenset({"features", "precision"})
    # Its call takes ``full_size``: the pair's boxes cut again at the full working size, on demand.
    takes_full_size = True

    def __init__(
        self,
        features: str | None = None,
        precision: str | None = None,
        matcher: str | None = None,
        input_size: int | None = None,
        max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
        solver: str = "poselib",
        threshold_px: float = 1.0,
        seed: int = 0,
        gate: CascadeGate = GATE,
        max_upsample: float | None = DEFAULT_MAX_UPSAMPLE,
        match_keypoints: int | None = None,
        precheck: dict[str, MatcherPrecheck] | None = None,
        **_: object,
    ) -> None:
        from dvmcli.features import compute_dtype, default_matcher, get_extractor, get_matcher, weight_files
        from dvmcli.features.sources import sha256

        # "a,b": a cascade; b runs only where a is not confident (CASCADE_STOP).
        self.features = features or DEFAULT_FEATURES
        names = [n.strip() for n in self.features.split(",") if n.strip()]
        if not names:
            raise ValueError("features: give an extractor name, or several separated by commas")
        if matcher is not None and len(names) > 1:
            raise ValueError("a matcher can be named only for a single extractor, not for a cascade")
        # "auto" (None), "fp32" or "bf16": what the learned extractors and LightGlue compute in.
        # Checked here, since SIFT and mutual NN ignore it (ValueError: unknown names).
        compute_dtype(precision)
        self._stage_names = [(n, matcher or default_matcher(n)) for n in names]  # ValueError: unknown names

        def build(n: str, m: str):
            ex = get_extractor(n, max_keypoints=max_keypoints, precision=precision)
            return ex, get_matcher(m, n, precision=precision)

        self._build = build
        # Built when first run: a cascade's later stages cost start-up (ALIKED's LightGlue
        # ~0.7 s) that pairs the first stage answers never need.
        self.stages: list[tuple | None] = [build(*self._stage_names[0])] + [None] * (len(names) - 1)
        self.extractor, self.matcher = self.stages[0]
        self.input_size = int(input_size or max(_INPUT_SIZE.get(n, DEFAULT_INPUT_SIZE) for n in names))  # px
        self.solver = solver  # "poselib" or "opencv"
        self.threshold_px = float(threshold_px)  # inlier threshold, crop pixels
        self.seed = int(seed)  # RANSAC seed, so results are reproducible
        self.max_keypoints = int(max_keypoints)  # extracted per crop, for every extractor of the cascade
        # What each stage's matcher sees per crop: the best-scored this many (None: per extractor,
        # _MATCH_KEYPOINTS, else all).
        self.match_keypoints = [
            min(self.max_keypoints, int(match_keypoints or _MATCH_KEYPOINTS.get(n, self.max_keypoints)))
            for n, _ in self._stage_names
        ]
        # Per stage: when its learned matcher is skipped (None: always run; mutual nearest
        # neighbours are no learned matcher and are never pre-checked).
        checks = _PRECHECK if precheck is None else precheck
        self.precheck = [None if m == "mnn" else checks.get(n) for n, m in self._stage_names]
        self.gate = gate  # when a later cascade stage runs
        self.max_upsample = max_upsample  # crop side <= this x the object's square (None: input_size)
        files = tuple(dict.fromkeys(f for n, m in self._stage_names for f in weight_files(n, m)))
        self.weights_name = "+".join(files) if files else None
        shas = [s for s in (sha256(f) for f in files) if s]
        self.sha256 = shas[0] if len(shas) == 1 else ("+".join(s[:16] for s in shas) or None)
        self.last_stats: MatchStats | None = None  # of the latest call, for calibration scripts
        # Features of the latest crops by content, per extractor (so that a pair the first
        # stage answers does not push the reference out of the second stage's): a batch
        # against one reference (folder mode, a pairs file in reference_order) extracts it once.
        self._cache: dict[int, OrderedDict[tuple, object]] = {}

    def crop_size(self, side_px: float) -> int:
        """Crop side for an object square of ``side_px`` image pixels: ``input_size``, or less where
        that would upsample the object more than ``max_upsample`` times (a multiple of 32, at
        least :data:`dvmcli.sizes.MIN_INPUT_SIZE`)."""
        return working_size(side_px, self.input_size, self.max_upsample)

    def clear_cache(self) -> None:
        """Forget the cached crop features (benchmarks time each pair from nothing)."""
        self._cache.clear()

    def stage(self, i: int) -> tuple:
        """The ``(extractor, matcher)`` of cascade stage ``i``, built on first use."""
        if self.stages[i] is None:
            self.stages[i] = self._build(*self._stage_names[i])
        return self.stages[i]

    def _extract(self, extractor, crop: np.ndarray):
        digest = hashlib.blake2b(np.ascontiguousarray(crop).data, digest_size=16).digest()
        key = (crop.shape, digest)
        cache = self._cache.setdefault(id(extractor), OrderedDict())
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        f = extractor(crop)
        cache[key] = f
        while len(cache) > FEATURE_CACHE:
            cache.popitem(last=False)
        return f

    def mutual_check(self, i: int, f0, f1):
        """Stage ``i``'s :class:`MatcherPrecheck` on the features its matcher would see:
        ``(mutual matches, verdict, counts)`` (:meth:`MatcherPrecheck.verdict`; ``counts``: how
        many mutual and, where the rule has them, distinct matches), or None where the stage has
        no check."""
        from dvmcli.features.matchers import mutual_neighbours  # torch: imported with the features

        check = self.precheck[i]
        if check is None:
            return None
        counted = mutual_neighbours(f0, f1, check.floors)
        counts = tuple(len(m) for m in counted)
        return counted[0], check.verdict(*counts), counts

    def matcher_points(self, i: int, f0, f1, verdict: str | None):
        """The features stage ``i``'s matcher sees after its check's ``verdict``: the
        ``easy_keypoints`` best of each crop on an easy pair, else ``f0, f1`` as given."""
        if verdict == "easy":
            k = self.precheck[i].easy_keypoints
            return f0.strongest(k), f1.strongest(k)
        return f0, f1

    def _stage(self, i: int, ref_crop, query_crop, K_ref, K_query):
        """One cascade stage: ``(solution or None, confidence, MatchStats, matches, record)``;
        ``record`` is the stage's evidence for the result (JSON-ready)."""
        extractor, matcher = self.stage(i)
        f0, f1 = self._extract(extractor, ref_crop), self._extract(extractor, query_crop)
        n_kp = (len(f0), len(f1))  # what was extracted: the gate's evidence of texture
        k = self.match_keypoints[i]
        f0, f1 = f0.strongest(k), f1.strongest(k)
        checked = self.mutual_check(i, f0, f1)
        rec = {"features": self._stage_names[i][0], "matcher": self._stage_names[i][1],
               "keypoints": list(n_kp), "precheck": None}  # fmt: skip
        if checked is not None:
            names = ("mutual", "distinct")
            rec["precheck"] = {"verdict": checked[1], **dict(zip(names, checked[2], strict=False))}
        if checked is not None and checked[1] == "skip":
            mnn = checked[0]
            pts = (f0.keypoints[mnn.idx0], f1.keypoints[mnn.idx1])
            rec.update(
                matched_points=[0, 0],
                matches=len(mnn),
                inliers=0,
                model="precheck",
                confidence=0.0,
                matrix=None,
            )
            return None, 0.0, MatchStats(n_kp, len(mnn), 0, "precheck"), pts, rec
        f0, f1 = self.matcher_points(i, f0, f1, None if checked is None else checked[1])
        m = matcher(f0, f1)
        sol = None
        p0, p1 = f0.keypoints[m.idx0], f1.keypoints[m.idx1]
        if len(m) >= 8:
            sol = solve_rotation(p0, p1, K_ref, K_query, self.solver, self.threshold_px, self.seed)
        if sol is not None and not np.all(np.isfinite(sol.R)):
            sol = None
        conf = 0.0 if sol is None else matching_confidence(sol.n_inliers, len(m))
        stats = MatchStats(
            n_kp, len(m), 0 if sol is None else sol.n_inliers, "none" if sol is None else sol.model
        )
        rec.update(matched_points=[len(f0), len(f1)], matches=stats.matches, inliers=stats.inliers,
                   model=stats.model, confidence=round(conf, 6))  # fmt: skip
        # Each stage's own answer, so a cascade or threshold change can be replayed from results.
        rec["matrix"] = None if sol is None else np.round(sol.R, 7).tolist()
        return sol, conf, stats, (p0, p1), rec

    def __call__(self, ref_crop, query_crop, K_ref, K_query, full_size=None) -> RotationEstimate:
        return self.estimate(ref_crop, query_crop, K_ref, K_query, full_size)[0]

    def _cascade(self, ref_crop, query_crop, K_ref, K_query):
        """The cascade on one pair of crops: ``(solution, confidence, MatchStats, matches, record,
        evidence)``, the most confident stage's (:func:`cascade_pick`)."""
        share = min(ref_crop.shape[0], query_crop.shape[0]) / self.input_size  # of the full working size
        stages, gates = [], []
        evidence = {"crop_px": [int(ref_crop.shape[0]), int(query_crop.shape[0])],
                    "stages": stages, "gate": gates}  # fmt: skip

        def runs():
            for i in range(len(self.stages)):
                run = self._stage(i, ref_crop, query_crop, K_ref, K_query)
                stages.append(run[4])
                last = i + 1 == len(self.stages)
                # Recorded before the yield: cascade_pick stops consuming at a confident stage.
                if not last:
                    go, why = gate_decision(run[2], run[1], self.max_keypoints, share, self.gate)
                    gates.append({"after": run[4]["features"], "next": self._stage_names[i + 1][0],
                                  "runs": go, "why": why})  # fmt: skip
                yield run
                if last or not go:
                    return

        return (*cascade_pick(runs(), lambda run: run[1], self.gate.stop), evidence)

    def _enlarged(self, crop: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``crop`` resized to the full working size (bilinear, as crops are cut) and its intrinsics
        (corner-origin pixels: ``K`` scales exactly); unchanged where it is that size already."""
        s = self.input_size / crop.shape[0]
        if s == 1:
            return crop, K
        big = cv2.resize(crop, (self.input_size, self.input_size), interpolation=cv2.INTER_LINEAR)
        return big, np.diag([s, s, 1.0]) @ np.asarray(K, np.float64)

    def estimate(
        self, ref_crop, query_crop, K_ref, K_query, full_size=None
    ) -> tuple[RotationEstimate, tuple]:
        """The estimate and the tentative matches it came from: ``(p_ref, p_query)``,
        ``(M, 2)`` float pixels of the two crops (corner origin), outliers included.

        ``full_size``: a callable that returns the same two boxes cut at the full working size from
        their images, ``(ref_crop, query_crop, K_ref, K_query)``, for a small object's second pass
        (:attr:`CascadeGate.recheck_small`); None: the crops are enlarged instead (a second
        interpolation: on the suite's small textured objects it won back 1.4 deg of the 1.9 that
        cutting them again did).
        """
        sol, conf, stats, pts, rec, evidence = self._cascade(ref_crop, query_crop, K_ref, K_query)
        recheck = self.gate.recheck_small
        small = min(ref_crop.shape[0], query_crop.shape[0]) < self.input_size
        if recheck is not None and small and sol is not None and recheck <= conf < self.gate.stop:
            if full_size is not None:
                r, q, Kr, Kq = full_size()
            else:
                (r, Kr), (q, Kq) = self._enlarged(ref_crop, K_ref), self._enlarged(query_crop, K_query)
            sr, sq = r.shape[0] / ref_crop.shape[0], q.shape[0] / query_crop.shape[0]
            again = self._cascade(r, q, Kr, Kq)
            evidence["full_size"] = again[5]
            evidence["full_size"]["why"] = (
                f"a small object's unsure answer: {conf:.2f} in [{recheck:g}, {self.gate.stop:g})"
            )
            if again[0] is not None and again[1] > conf:
                sol, conf, stats, (p0, p1), rec = again[:5]
                pts = (p0 / sr, p1 / sq)  # back to the crops' pixels
                evidence["best_pass"] = "full size"
        self.last_stats = stats
        if sol is None:
            st = self.last_stats
            if st.model == "precheck":
                why = f"only {st.matches} clear descriptor matches"
            elif st.matches < 8:
                why = f"only {st.matches} feature matches"
            else:
                why = "no consistent two-view geometry"
            evidence["best_stage"] = None
            return RotationEstimate(np.eye(3), 0.0, (f"{why}; rotation unknown",), evidence=evidence), pts
        evidence["best_stage"] = rec["features"]
        warns = ("few consistent matches; rotation unreliable",) if conf < 0.3 else ()
        return RotationEstimate(sol.R, conf, warns, stage=rec["features"], evidence=evidence), pts
