"""What every rotation backend shares: :class:`RotationEstimate`, the backend protocol and the
registry. Backends import this module, never the package, so the package can import them
without a circle."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dvmcli.registry import Registry

__all__ = ["ROTATIONS", "RotationBackend", "RotationEstimate", "crop_size"]


@dataclass(frozen=True)
class RotationEstimate:
    """Output of a rotation backend for one pair."""

    delta_R: np.ndarray  # (3,3) float64, reference camera -> query camera
    confidence: float  # in [0, 1]; low means do not trust delta_R
    warnings: tuple[str, ...] = field(default=())  # why the estimate may be poor
    source: str | None = None  # which method answered, for backends that combine several
    # The stage that produced ``delta_R``: an extractor of the matcher's cascade ("xfeat",
    # "aliked-n16", ...), or the fallback ("identity", "dvmnet", ...); None: the backend's name.
    stage: str | None = None
    # What the stages saw (JSON-ready): keypoints per crop, matches, inliers, the matcher's
    # pre-check and the cascade gate's decisions with their reasons. None: the backend keeps none.
    evidence: dict | None = None


class RotationBackend(Protocol):
    name: str  # registry name
    input_size: int  # side of the square crops it wants, pixels (at most, where it has crop_size)
    weights_name: str | None  # weights it runs with, None for classical methods
    sha256: str | None  # sha256 of the weights file
    accepts: frozenset[str]  # which of the options "weights", "features", "fallback", "precision" it uses

    def __call__(
        self, ref_crop: np.ndarray, query_crop: np.ndarray, K_ref: np.ndarray, K_query: np.ndarray
    ) -> RotationEstimate: ...


def crop_size(backend: RotationBackend, side_px: float) -> int:
    """Side, in pixels, of the square crop ``backend`` wants of a square that spans ``side_px``
    image pixels: its ``crop_size(side_px)`` where it chooses by the object's size, else its
    fixed ``input_size``."""
    choose = getattr(backend, "crop_size", None)
    return int(choose(side_px)) if choose is not None else int(backend.input_size)


ROTATIONS: Registry[RotationBackend] = Registry("rotation")
