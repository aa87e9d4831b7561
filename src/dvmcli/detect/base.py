"""What every detector shares: the :class:`Detection` result, the registry and the two simple
backends (``given``, ``full-image``). Backends import this module, never the package, so the
package can import them without a circle."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dvmcli.errors import InputError
from dvmcli.registry import Registry

__all__ = ["DETECTORS", "Detection", "Detector", "FullImage", "GivenBox", "check_box_in_image"]


@dataclass(frozen=True)
class Detection:
    """One box in image pixels (origin: top-left corner of the top-left pixel)."""

    xyxy: tuple[float, float, float, float]  # x0, y0, x1, y1, pixels
    score: float  # detector confidence in [0, 1] (1 for a given box)
    similarity: float | None  # cosine similarity to the reference, if re-ranked
    source: str  # "given" | "detector" | "full-image" (CONTRACT.md)
    proposals: tuple[dict, ...] = ()  # ranked candidates {"xyxy", "score", "similarity"}, best first
    warnings: tuple[str, ...] = ()  # what the detector could not do (ungrounded prompt words, ...)
    calibrated: bool = False  # score is a probability that the box is on the object (the lite detector's)

    def to_dict(self) -> dict:
        d = {
            "xyxy": [float(v) for v in self.xyxy],
            "score": float(self.score),
            "similarity": None if self.similarity is None else float(self.similarity),
            "source": self.source,
        }
        if self.proposals:
            d["proposals"] = [dict(p) for p in self.proposals]
        return d


class Detector(Protocol):
    name: str

    def __call__(
        self,
        image: np.ndarray,
        prompt: str | None = None,
        reference: np.ndarray | None = None,
        box: tuple[float, float, float, float] | None = None,
        reference_box: tuple[float, float, float, float] | None = None,
    ) -> Detection: ...


DETECTORS: Registry[Detector] = Registry("detector")


def check_box_in_image(box, width: int, height: int, what: str = "bbox") -> tuple[float, ...]:
    """Clip a box to the image; refuse one that lies (almost) entirely outside it."""
    x0, y0, x1, y1 = (float(v) for v in box)
    cx0, cy0, cx1, cy1 = max(x0, 0.0), max(y0, 0.0), min(x1, float(width)), min(y1, float(height))
    if cx1 - cx0 < 1 or cy1 - cy0 < 1:
        raise InputError(f"{what} {[x0, y0, x1, y1]} lies outside the {width}x{height} image")
    return cx0, cy0, cx1, cy1


@DETECTORS.register("given")
class GivenBox:
    """The user's box (--bbox), checked against the image."""

    name = "given"

    def __call__(self, image, prompt=None, reference=None, box=None, reference_box=None) -> Detection:
        if box is None:
            raise InputError("detector 'given' needs a box (--bbox x0,y0,x1,y1 or 'bbox' in the pairs file)")
        h, w = image.shape[:2]
        return Detection(check_box_in_image(box, w, h), 1.0, None, "given")


@DETECTORS.register("full-image")
class FullImage:
    """The whole image as the box: for photos already centred on the object."""

    name = "full-image"

    def __call__(self, image, prompt=None, reference=None, box=None, reference_box=None) -> Detection:
        h, w = image.shape[:2]
        return Detection((0.0, 0.0, float(w), float(h)), 1.0, None, "full-image")
