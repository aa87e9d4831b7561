"""Typed, frozen configuration of the estimation pipeline."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EstimatorConfig"]


@dataclass(frozen=True)
class EstimatorConfig:
    """How :class:`dvmcli.api.Estimator` runs; every field has a CLI flag."""

    rotation: str = "fused"  # rotation backend name (dvmcli.rotation.ROTATIONS)
    weights: str | None = None  # weights path or bundled name for learned rotation backends
    features: str | None = None  # feature extractor for matching backends (dvmcli.features.EXTRACTORS)
    detector: str | None = None  # detector name; None: "given" with a box, else default_detector
    default_detector: str = "full-image"  # detector used when no box and no --detector is given
    crop_scale: float = 1.15  # square crop side / longer box side (the paper code's factor)
    device: str = "cpu"  # torch device for learned backends: "cpu" or "cuda"
    record_timings: bool = True  # False: timings are 0, so identical inputs give byte-identical JSON

    def __post_init__(self) -> None:
        if not self.crop_scale > 0:
            raise ValueError(f"crop_scale must be positive, got {self.crop_scale}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"unknown device {self.device!r}; valid: cpu, cuda, cuda:N")
