"""What an estimate answers (:class:`PoseResult`), and the references a multi-reference one takes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dvmcli.detect import Detection
from dvmcli.geometry import geodesic_angle_deg, matrix_to_quaternion
from dvmcli.translation import TranslationEstimate

__all__ = ["ImageLike", "PoseResult", "Reference"]

ImageLike = str | Path | np.ndarray


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


@dataclass(frozen=True)
class PoseResult:
    """The pose of the object in the query relative to the reference.

    Frames: OpenCV cameras; ``delta_R`` ``(3,3)`` maps reference-camera
    coordinates to query-camera coordinates, ``R_q = delta_R @ R_r``.
    """

    id: str  # pair id
    ref: str  # reference image (path, or "<array>")
    query: str  # query image
    delta_R: np.ndarray  # (3,3) relative rotation, reference camera -> query camera
    query_rotation: np.ndarray | None  # (3,3) R_q, object -> query camera, if R_r was given
    translation: TranslationEstimate  # query object centre, query camera frame
    bbox: Detection  # query box, query pixels
    ref_bbox: Detection  # reference box, reference pixels
    confidence: float  # in [0, 1]: the rotation's, times the box's score where a calibrated detector found it
    timings_ms: dict[str, float]  # detect, rotation, total
    model: dict[str, Any]  # rotation, weights, sha256, detector
    K: np.ndarray  # (3,3) query intrinsics used
    K_ref: np.ndarray  # (3,3) reference intrinsics used
    ref_rotation: np.ndarray | None = None  # (3,3) R_r as given
    warnings: tuple[str, ...] = field(default=())
    stage: str | None = None  # what produced delta_R: "xfeat", "aliked-n16", "identity", "dvmnet", ...
    evidence: dict | None = None  # what the rotation stages saw, and why each ran or stopped

    @property
    def angle_deg(self) -> float:
        """Rotation angle of ``delta_R``, degrees."""
        R = torch.as_tensor(self.delta_R, dtype=torch.float64)
        return float(geodesic_angle_deg(R, torch.eye(3, dtype=torch.float64)))

    def to_dict(self) -> dict:
        """The contract's result JSON object."""
        q = matrix_to_quaternion(torch.as_tensor(self.delta_R, dtype=torch.float64)).numpy()
        t = self.translation
        return {
            "id": self.id,
            "ref": self.ref,
            "query": self.query,
            "rotation": {
                "matrix": _floats(self.delta_R),
                "quaternion_xyzw": _floats(q),
                "angle_deg": self.angle_deg,
                "query_rotation": None if self.query_rotation is None else _floats(self.query_rotation),
                "stage": self.stage,
                "evidence": self.evidence,
            },
            "translation": {
                "direction": _floats(t.direction),
                "vector": None if t.vector is None else _floats(t.vector),
                "depth": t.depth,
                "center_px": [float(c) for c in t.center_px],
            },
            "bbox": self.bbox.to_dict(),
            "ref_bbox": self.ref_bbox.to_dict(),
            "confidence": float(min(max(self.confidence, 0.0), 1.0)),
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            "model": dict(self.model),
            "warnings": list(self.warnings),
            "error": None,
            "K": _floats(self.K),
            "K_ref": _floats(self.K_ref),
            "ref_rotation": None if self.ref_rotation is None else _floats(self.ref_rotation),
        }


@dataclass(frozen=True)
class Reference:
    """One reference view for :meth:`Estimator.estimate_multi`."""

    image: ImageLike  # path or (H, W, 3) uint8 RGB
    rotation: Any  # (3,3) R_r, object -> this reference camera (needed to combine references)
    bbox: Any = None  # object box in this image, xyxy px; None: the image is an object crop
    K: Any = None  # intrinsics of this image; None: as the query's when sizes match, else default
    depth: float | None = None  # object depth in this view, for a metric translation
