"""The ``lite`` open-set detector: class-agnostic proposals on XFeat, re-ranked by the reference.

The paper's detector in two steps, on the features layer instead of
GroundingDINO and DINOv2:

1. Proposals. A small head trained here (:class:`ProposalHead`, on `dvm synth
   --scenes`) reads frozen XFeat maps of the query plus colour statistics and
   predicts, per 8x8-pixel cell, an object-centre heatmap, the box size and a
   foreground map (CenterNet's decoding, class-agnostic). Colour words of the
   prompt (:mod:`dvmcli.detect.prompt`) add the connected regions of that colour.
2. Ranking. Each proposal is scored by logistic regression (fitted on synth
   training scenes, stored with the head) on: its objectness, the prompt's
   colour inside it, the cosine similarity of its averaged XFeat descriptors to
   the reference's (the role DINOv2 plays in the paper), colour-histogram
   agreement, and dense matching evidence (how well the reference's cells find
   mutual nearest neighbours inside the box).

The stages, one module each: the first stage (:mod:`~dvmcli.detect.proposals`, with the heads
of :mod:`~dvmcli.detect.heads` and the ranking of :mod:`~dvmcli.detect.ranking`), the second
(:mod:`~dvmcli.detect.second_stage`), the last look (:mod:`~dvmcli.detect.last_look`); this module
loads the weights and runs them in order (:meth:`LiteDetector.__call__`); how each runs is
:class:`~dvmcli.detect.lite_config.LiteConfig`.

Frames: boxes are ``(x0, y0, x1, y1)`` pixels of the image given, origin at the
top-left corner of the top-left pixel. The working image is the query resized
so its longer side is :meth:`LiteDetector.size_for` (each side a multiple of 32):
the working size, or up to ``max_working_size`` for a larger query.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from dvmcli.detect.base import DETECTORS, Detection
from dvmcli.detect.heads import AppearanceHead, ProposalHead, TargetHead, detector_parts
from dvmcli.detect.last_look import last_look
from dvmcli.detect.lite_config import DEFAULT_WORKING_SIZE, LiteConfig
from dvmcli.detect.proposals import first_stage, trained_working_size
from dvmcli.detect.ranking import RANK_FEATURES, rank
from dvmcli.detect.reference import Reference, reference_features
from dvmcli.detect.refine import fusion_uses_similarity, refine_parts
from dvmcli.detect.second_stage import prescreen, reference_outline, refine_best, second_stage
from dvmcli.detect.verify import verify_parts
from dvmcli.errors import WeightsError

__all__ = ["LiteConfig", "LiteDetector"]


@DETECTORS.register("lite", help="class-agnostic proposals on XFeat, ranked by prompt colour and reference")
class LiteDetector:
    """The default detector: see the module docstring. Called as ``det(image, prompt=, reference=)``."""

    name = "lite"

    def __init__(self, config: LiteConfig | None = None, head: ProposalHead | None = None,
                 ranker: dict[str, torch.Tensor] | None = None, pretrained: bool = True,
                 appearance: AppearanceHead | None = None, target: TargetHead | None = None,
                 refiner=None, fusion: dict[str, torch.Tensor] | None = None, verifier=None,
                 **overrides) -> None:  # fmt: skip
        """``overrides`` replace fields of ``config`` (``ranking="prompt"``, ``weights=PATH``)."""
        from dataclasses import replace

        from dvmcli.features import get_extractor
        from dvmcli.weights import load_state_dict, resolve_weights

        self.config = replace(config or LiteConfig(), **overrides)
        self.extractor = get_extractor("xfeat", pretrained=pretrained)
        self.head = head or ProposalHead()
        self.appearance: AppearanceHead | None = appearance
        self.target: TargetHead | None = target
        self.refiner = refiner  # the second stage's RefineHead, or None
        self.fusion: dict[str, torch.Tensor] = dict(fusion or {})
        self.verifier = verifier  # the second stage's VerifyNet, or None
        self.weights_name, self.sha256 = "random", ""
        if head is None and pretrained:
            rw = resolve_weights(self.config.weights)
            state = load_state_dict(rw.path)
            head_state, self.appearance, self.target, ranker = detector_parts(state)
            try:
                self.refiner, self.fusion = refine_parts(state)
            except (RuntimeError, KeyError) as exc:
                first = str(exc).splitlines()[0]
                raise WeightsError(f"{rw.path}: its refinement head does not load ({first})") from None
            try:
                self.verifier = verify_parts(state)
            except (RuntimeError, KeyError) as exc:
                first = str(exc).splitlines()[0]
                raise WeightsError(f"{rw.path}: its verifier does not load ({first})") from None
            if fusion_uses_similarity(self.fusion) and self.verifier is None:
                raise WeightsError(f"{rw.path}: its score fusion weighs a verifier the file does not have")
            try:
                self.head.load_state_dict(head_state, strict=True)
            except RuntimeError as exc:
                first = str(exc).splitlines()[0]
                raise WeightsError(f"{rw.path}: not lite-detector weights ({first})") from None
            self.weights_name, self.sha256 = rw.name, rw.sha256
            trained_at = trained_working_size(rw.path)
        else:
            trained_at = None
        # The scale the heads learned objects at: a detector run at another one sees other sizes.
        self.working_size = int(self.config.working_size or trained_at or DEFAULT_WORKING_SIZE)
        # Channels-last weights make the heads' convolutions run channels-last: 0.93x the
        # detector's time a query (two threads, the bundled examples at 640x480, interleaved),
        # the same boxes within 5e-5 px.
        for part in (self.head, self.appearance, self.target, self.refiner, self.verifier):
            if part is not None:
                part.eval().to(memory_format=torch.channels_last)
        # Ranking: per ranking name, weights over RANK_FEATURES (0 where unused) and a bias.
        # Rankers fitted before features were added weigh the new ones 0.
        self.ranker = {
            k: F.pad(v, (0, len(RANK_FEATURES) - v.shape[-1])) if k.endswith((".w", ".w1")) else v
            for k, v in (ranker or {}).items()
        }
        self._ref_cache: tuple[str, Reference] | None = None
        self.last_proposals: list[dict] = []
        self.whole_image_features: np.ndarray | None = None  # rank features of the whole image, last call

    def clear_cache(self) -> None:
        """Forget the last reference's features (they are reused while the reference stays the same)."""
        self._ref_cache = None

    @property
    def similarity_index(self) -> int:
        """The rank feature reported as ``bbox.similarity``: the cosine of the averaged learned
        appearance embeddings where the weights have them, else of the averaged raw XFeat descriptors."""
        return RANK_FEATURES.index("appearance" if self.appearance is not None else "similarity")

    # ------------------------------------------------------------------ the stages
    def reference_features(self, image: np.ndarray, box=None) -> Reference:
        """The reference box's features (:func:`dvmcli.detect.reference.reference_features`)."""
        return reference_features(self, image, box)

    def proposals(self, image: np.ndarray, prompt: str | None = None, reference: np.ndarray | None = None,
                  reference_box=None):  # fmt: skip
        """Every proposal of ``image``: boxes ``(N, 4)`` image px, their ranking inputs ``(N,
        len(RANK_FEATURES))`` and the parsed prompt (:func:`dvmcli.detect.proposals.first_stage`)."""
        return first_stage(self, image, prompt, reference, reference_box)

    def rank(self, feats: np.ndarray, ranking: str | None = None) -> np.ndarray:
        """``(N,)`` probabilities that each proposal is the object (:func:`dvmcli.detect.ranking.rank`)
        under a ranking (default ``LiteConfig.ranking``)."""
        return rank(self.ranker, feats, ranking or self.config.ranking)

    def size_for(self, w: int, h: int) -> int:
        """The working image's longer side for a ``w`` x ``h`` query, px: the working size, or the
        query's own longer side where that is larger, up to ``LiteConfig.max_working_size``."""
        cap = self.config.max_working_size
        if cap is None or max(w, h) <= self.working_size:
            return self.working_size
        return max(self.working_size, min(max(w, h), cap))

    @property
    def has_second_stage(self) -> bool:
        """Whether the weights hold what the second stage runs: refinement, appearance and target heads."""
        return self.refiner is not None and self.target is not None and self.appearance is not None

    def reference_outline(self, reference: np.ndarray, reference_box) -> np.ndarray:
        """The reference box's outline descriptor, once per reference (:mod:`dvmcli.detect.second_stage`)."""
        return reference_outline(self, reference, reference_box)

    def prescreen(self, image, reference, reference_box, boxes, p, order) -> np.ndarray:
        """The order in which the second stage takes the proposals
        (:func:`dvmcli.detect.second_stage.prescreen`)."""
        return prescreen(self, image, reference, reference_box, boxes, p, order)

    def refine_best(self, image, reference, reference_box, boxes, order, k: int | None = None):
        """The refinement head on the best ``k`` proposals
        (:func:`dvmcli.detect.second_stage.refine_best`)."""
        return refine_best(self, image, reference, reference_box, boxes, order, k)

    def second_stage(self, image, reference, reference_box, boxes, p, order) -> tuple[np.ndarray, ...]:
        """Boxes, probabilities and order after the second stage
        (:func:`dvmcli.detect.second_stage.second_stage`)."""
        return second_stage(self, image, reference, reference_box, boxes, p, order)

    def match_stage(self, image, reference, reference_box, boxes, p, order) -> tuple[np.ndarray, np.ndarray]:
        """Probabilities and order after the last look (:func:`dvmcli.detect.last_look.last_look`)."""
        return last_look(self, image, reference, reference_box, boxes, p, order)

    # ------------------------------------------------------------------ the call
    def __call__(self, image: np.ndarray, prompt: str | None = None, reference: np.ndarray | None = None,
                 box=None, reference_box=None) -> Detection:  # fmt: skip
        h, w = image.shape[:2]
        boxes, feats, parsed = self.proposals(image, prompt, reference, reference_box)
        ranking = self.config.ranking if reference is not None else "prompt"
        warnings = []
        if parsed.ungrounded:
            warnings.append(
                "the lite detector cannot ground the prompt word(s) "
                + ", ".join(repr(x) for x in parsed.ungrounded)
                + " (it reads colour names only)"
                + ("; the reference's features rank the proposals" if reference is not None else "")
            )
        if reference is None and not parsed.has_colour:
            warnings.append("no reference and no colour in the prompt: proposals ranked by objectness alone")
        if not len(boxes):
            self.last_proposals = []
            warnings.append("the detector found no object: the whole image was used")
            return Detection((0.0, 0.0, float(w), float(h)), 0.0, None, "full-image", (), tuple(warnings))
        p = self.rank(feats, ranking)
        order = np.argsort(-p, kind="stable")

        def ranked() -> tuple[dict, ...]:
            return tuple(
                {"xyxy": [float(v) for v in boxes[i]], "score": float(p[i]),
                 "similarity": float(feats[i, self.similarity_index]) if reference is not None else None}
                for i in order[: self.config.keep]
            )  # fmt: skip

        best = order[0]
        whole, margin = self.whole_image_features, self.config.whole_image_margin
        if margin is not None and whole is not None and reference_box is None:
            # Decided on the first stage's scores, which the rule was tuned on: the fused scores run
            # higher, and with them the rule let six fox queries be cut to parts of the scene.
            k = self.similarity_index
            unsure = p[best] < self.config.whole_image_min_score
            if feats[best, k] < whole[k] + margin or unsure:
                why = (
                    f"the best proposal's score {p[best]:.2f} < {self.config.whole_image_min_score}"
                    if unsure
                    else f"no proposal resembles it clearly better than the whole query "
                    f"({feats[best, k]:.2f} vs {whole[k]:.2f} + {margin})"
                )
                warnings.append(f"the reference is used whole and {why}: the whole query was used")
                full = (0.0, 0.0, float(w), float(h))
                props = ranked()
                self.last_proposals = list(props)
                return Detection(full, float(p[best]), float(whole[k]), "full-image", props, tuple(warnings))
        if reference is not None and ranking != "prompt":
            order = self.prescreen(image, reference, reference_box, boxes, p, order)
            boxes, p, order = self.second_stage(image, reference, reference_box, boxes, p, order)
            p, order = self.match_stage(image, reference, reference_box, boxes, p, order)
            best = order[0]
        props = ranked()
        self.last_proposals = list(props)
        if p[best] < self.config.min_score:
            warnings.append(
                f"no confident detection (best score {p[best]:.2f} < {self.config.min_score}): "
                "the whole image was used"
            )
            return Detection((0.0, 0.0, float(w), float(h)), float(p[best]), None, "full-image",
                             props, tuple(warnings))  # fmt: skip
        sim = float(feats[best, self.similarity_index]) if reference is not None else None
        xyxy = tuple(float(v) for v in boxes[best])
        if p[best] < self.config.unsure_score:
            warnings.append(
                f"the object may be misdetected: the box's score {p[best]:.2f} < {self.config.unsure_score}"
            )
        return Detection(xyxy, float(p[best]), sim, "detector", props, tuple(warnings), calibrated=True)
