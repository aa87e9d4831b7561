"""Which detector an estimator runs, built once, with the options its configuration gives it.

An option a detector does not take is an error that names the flag and the detectors that take it,
so that ``--match-check`` beside ``--detector foundation`` fails instead of being ignored.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dvmcli.config import EstimatorConfig
from dvmcli.detect import Detection, get_detector
from dvmcli.errors import InputError

__all__ = ["DETECTOR_OPTIONS", "OPTION_FLAGS", "Detectors"]

# Which detector takes which option, and the flag that sets it (an option a detector ignores is an error).
DETECTOR_OPTIONS = {
    "lite": frozenset({"ranking", "weights", "second_stage", "match_check"}),
    "foundation": frozenset({"ranking", "proposals", "ranker"}),
}
OPTION_FLAGS = {"ranking": "--ranking", "weights": "--detector-weights", "proposals": "--proposal-model",
                "ranker": "--ranker-model", "second_stage": "--second-stage",
                "match_check": "--match-check"}  # fmt: skip


class Detectors:
    """The detectors of one estimator by name, each built on first use (``built``)."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.built: dict[str, Any] = {}

    @property
    def default(self) -> str:
        """The detector that finds a query box where none is given."""
        return self.config.detector or self.config.default_detector

    def __call__(self, name: str):
        """The detector ``name``, built on first use with the options the configuration gives it."""
        if name not in self.built:
            c = self.config
            given = {"ranking": c.detector_ranking, "weights": c.detector_weights,
                     "proposals": c.proposal_model, "ranker": c.ranker_model,
                     "second_stage": c.detector_second_stage,
                     "match_check": c.detector_match_check}  # fmt: skip
            given = {k: v for k, v in given.items() if v is not None}
            if name != (c.detector or c.default_detector):
                given = {}  # the options belong to the detector the user chose
            takes = DETECTOR_OPTIONS.get(name, frozenset())
            stray = sorted(set(given) - takes)
            if stray:
                flags = ", ".join(OPTION_FLAGS[k] for k in stray)
                users = sorted(n for n, t in DETECTOR_OPTIONS.items() if set(stray) <= t)
                only = ", ".join(users)
                raise InputError(f"{flags} do(es) not apply to the {name!r} detector (only to: {only})")
            self.built[name] = get_detector(name, **given)
        return self.built[name]

    def reference_box(self, ref_img: np.ndarray, prompt: str | None, cache, warnings: list[str]) -> Detection:
        """The reference's box when none is given: the whole image, unless a prompt finds the
        object in a reference that is not an object-centred crop (its box under
        ``config.ref_centred_area`` of the image). ``cache``: the
        :class:`~dvmcli.inputs.ReferenceCache` that keeps the last answer."""
        full = self("full-image")(ref_img)
        name = self.default
        if prompt is None or self.config.ref_detection == "never" or name in ("given", "full-image"):
            return full

        def find() -> tuple[Detection, str | None]:
            h, w = ref_img.shape[:2]
            det = self(name)(ref_img, prompt=prompt)
            x0, y0, x1, y1 = det.xyxy
            if det.source != "detector" or (x1 - x0) * (y1 - y0) >= self.config.ref_centred_area * w * h:
                return full, None
            box = ", ".join(f"{v:.0f}" for v in det.xyxy)
            warning = f"no ref_bbox: the detector found the object in the reference from the prompt ({box})"
            return Detection(det.xyxy, det.score, None, "detector"), warning

        box, warning = cache.box(ref_img, prompt, name, find)
        if warning is not None:
            warnings.append(warning)
        return box
