"""How the lite detector runs: :class:`LiteConfig`, each field with the measurement that chose it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvmcli.detect.ranking import RANKINGS

__all__ = ["DEFAULT_WEIGHTS", "DEFAULT_WORKING_SIZE", "LiteConfig"]

DEFAULT_WEIGHTS = "detector-lite"

DEFAULT_WORKING_SIZE = 320  # px, for weights that do not say what they were trained at


@dataclass(frozen=True)
class LiteConfig:
    """How the lite detector runs."""

    weights: str = DEFAULT_WEIGHTS  # head + ranking weights: a path or a bundled name
    # The query's longer side for proposals, px (sides rounded to multiples of 32). None: the size
    # the weights were trained at (`dvm train-detector --working-size`, in their metadata), else 320.
    working_size: int | None = None
    # A query larger than the working size runs at its own longer side up to this (None: always at
    # the working size). Shrinking the temple composites' 640x480 queries to 448 lost their small
    # objects (hit 0.250 at 448, 0.367 at 576, 0.350 at 640), while the 256 px studio scenes, already
    # enlarged to 448, lost hits when enlarged further (0.833 -> 0.817 at 576).
    max_working_size: int | None = 576
    max_proposals: int = 24  # heatmap peaks kept before ranking
    min_peak: float = 0.02  # heatmap peaks below this are no proposal
    nms_iou: float = 0.6  # proposals overlapping a better one more than this are dropped
    refine: bool = True  # also propose each box's foreground extent (see LiteDetector._refined)
    # The second stage (dvmcli.detect.refine): the first stage's best proposals re-examined on a
    # zoomed crop, their boxes corrected, their scores fused (and, for more than one, re-ranked).
    # 0: off. It needs a reference, a refinement head in the weights, and a ranking that reads the
    # reference ("both" or "reference"). 20: with the keypoint check after it (match_check), re-ranking
    # the best 20 found the most targets on the temple composites (hit 0.567 / 0.533 / 0.517 on three
    # sets at 7, 0.533 / 0.550 / 0.550 at 10, 0.567 / 0.550 / 0.567 at 14, 0.600 / 0.583 / 0.567 at 20,
    # 0.600 / 0.583 / 0.550 at 30) and on the tabletop scenes (0.520 -> 0.530 of 200), one in a hundred
    # fewer studio scenes (0.820 -> 0.810), for about a quarter more of the detector's time. Without
    # the check, 7 was best on held-out training-split scenes (3 to 20 compared there).
    second_stage: int = 20
    # Logits per unit of a proposal's outline cosine to the reference's beyond the proposals'
    # median (dvmcli.detect.keymatch.shape_similarities), added to the first stage's score only to
    # choose the ones the second stage refines (0: the first stage's order). It lets a proposal of
    # the reference's outline into the second stage where the first stage ranked it just out: at 0 /
    # 5 / 10 the three temple composite sets' hit rate 0.650 / 0.683 / 0.683, 0.683 / 0.700 / 0.700,
    # 0.650 / 0.667 / 0.667 (recall@10 0.800 / 0.817 / 0.833 on the first), the first 200 tabletop
    # scenes 0.510 at all three, the first 200 studio scenes 0.810 / 0.815 / 0.820.
    outline_prescreen: float = 10.0
    second_stage_passes: int = 1  # refine each box this many times (each pass re-crops around the last box)
    # The second stage in two steps: the best this many first, and the rest of second_stage only
    # where none of them reaches second_stage_sure (its fused probability); 0 or >= second_stage: all
    # in one batch. Where a refined box is already sure, the ones after it rarely win, and most of
    # a query's time goes to the crops: 58 of the first 100 studio scenes stopped after the first 7
    # and took 355 instead of 399 ms a query on average (one thread); the temple composites, where
    # few boxes are sure (4-6 of 60 stopped), and the tabletop scenes kept their hit rate (at 3
    # first, two composite sets lost one each; at 0.7 and 0.6 more stopped and the composites'
    # recall fell): docs/experiments/detector.md, "Refining in two steps".
    second_stage_first: int = 7
    second_stage_sure: float = 0.8
    # The last look (dvmcli.detect.keymatch): the best this many candidates after the second stage are
    # re-ranked by their keypoint matches to the reference box (0: off; it needs a reference). After
    # the second stage's 20, checking 14 instead of 10 found 0.600 / 0.633 / 0.617 of the three temple
    # composite sets (0.600 / 0.583 / 0.567 at 10), as many of 200 tabletop scenes (0.530) and one
    # fewer of 200 studio scenes (0.810 -> 0.805). Before the second stage re-ranked 20, 14 had
    # found one or two more composites and lost one tabletop and one studio scene.
    match_check: int = 14
    # The target head's best peaks added as proposals (0: none; needs a reference), kept beside the
    # max_proposals of the proposal head: ranked by the proposal head's objectness, they used to be
    # crowded out where the scene holds many objects. On the temple composites the two heads' peaks
    # (24 and 6, 24 and 12) held a box at IoU >= 0.5 in 0.650 and 0.733 of the queries.
    target_proposals: int = 12
    # Boxes of image segments (dvmcli.detect.segments: Felzenszwalb's segments and their touching
    # pairs, at segment_scale) where a reference is given: class-agnostic boxes where the heads,
    # learned on renders, miss real objects. All are ranked by the first stage (their "segment"
    # rank feature 1), and the best this many, after non-maximum suppression at nms_iou, join the
    # heads' proposals. 0: off.
    segment_proposals: int = 0
    segment_scale: float = 100.0  # Felzenszwalb's scale: higher, fewer and larger segments
    # A reference used whole (no reference box) is an object-centred photo; then the whole query is
    # used too unless a proposal's appearance cosine beats the whole query's by this much (None: never).
    whole_image_margin: float | None = 0.1
    # ... and unless the ranking gives that proposal at least this probability: on object-centred
    # photos an unsure box is more often a part or the background than the object. With the
    # 448-px file, 0.5, 0.6, 0.7 and 0.8 let 4, 1, 0 and 0 of the 60 real fox queries be cut to a
    # part of the scene (each then lost its answer); 0.8 keeps a margin.
    whole_image_min_score: float = 0.8
    ranking: str = "both"  # "both", "prompt" (objectness + colour) or "reference" (its features only)
    min_score: float = 0.05  # below this ranking probability: no detection, the whole image is used
    # Below this bbox.score a warning says the object may be misdetected. The score is a probability
    # that the box is on the object (the rankers' and the fusions' logistic outputs, the last look's
    # calibrated: dvmcli.detect.keymatch.calibrate; all fitted on held-out scenes), so below 0.5 a
    # miss is likelier than a hit; the estimate's confidence is multiplied by it too
    # (Detection.calibrated).
    unsure_score: float = 0.5
    keep: int = 10  # proposals reported in the result (best first)
    threads: int | None = None  # torch threads; None leaves torch's setting

    def __post_init__(self) -> None:
        if self.ranking not in RANKINGS:
            raise ValueError(f"unknown ranking {self.ranking!r}; valid: {', '.join(sorted(RANKINGS))}")
        if self.working_size is not None and self.working_size < 64:
            raise ValueError(f"working_size must be at least 64, got {self.working_size}")
        if self.max_working_size is not None and self.max_working_size < 64:
            raise ValueError(f"max_working_size must be at least 64 or None, got {self.max_working_size}")
        if self.match_check < 0:
            raise ValueError(f"match_check must be >= 0, got {self.match_check}")
        if self.segment_proposals < 0 or not self.segment_scale > 0:
            raise ValueError(
                f"segment_proposals must be >= 0 and segment_scale > 0, got {self.segment_proposals}, "
                f"{self.segment_scale}"
            )
        if not (np.isfinite(self.outline_prescreen) and self.outline_prescreen >= 0):
            raise ValueError(f"outline_prescreen must be a finite number >= 0, got {self.outline_prescreen}")
        if self.second_stage_first < 0:
            raise ValueError(f"second_stage_first must be >= 0, got {self.second_stage_first}")
        if not 0.0 < self.second_stage_sure <= 1.0:
            raise ValueError(f"second_stage_sure must be in (0, 1], got {self.second_stage_sure}")
        if self.second_stage < 0 or self.second_stage_passes < 1:
            raise ValueError(
                f"second_stage must be >= 0 and second_stage_passes >= 1, got {self.second_stage}, "
                f"{self.second_stage_passes}"
            )
