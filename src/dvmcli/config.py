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
    # fused backend, where the matcher is not confident: "identity", "network" or "matches"
    # (dvmcli.rotation.fused.FALLBACKS); None: the backend's default (identity)
    fallback: str | None = None
    # matching backends: "auto", "fp32" or "bf16" (dvmcli.features.PRECISIONS), what XFeat and
    # LightGlue compute in (ALIKED stays float32); None: "auto", bfloat16 where the CPU has it natively
    precision: str | None = None
    detector: str | None = None  # detector name; None: "given" with a box, else default_detector
    default_detector: str = "lite"  # detector used when no box and no --detector is given
    detector_ranking: str | None = None  # lite detector: "both", "prompt" or "reference"; None: its default
    detector_weights: str | None = None  # lite detector weights path or bundled name; None: bundled default
    # lite detector: how many of its best proposals the second stage refines and re-ranks (0: off);
    # None: its default (dvmcli.detect.lite.LiteConfig.second_stage)
    detector_second_stage: int | None = None
    # lite detector: how many of its best candidates its keypoint check re-ranks (0: off);
    # None: its default (dvmcli.detect.lite.LiteConfig.match_check)
    detector_match_check: int | None = None
    proposal_model: str | None = None  # foundation detector: local OWLv2 / GroundingDINO folder
    ranker_model: str | None = None  # foundation detector: local DINOv2 folder or facebookresearch file
    # "never": a reference without a box is an object-centred crop (the contract's default);
    # "auto": with a prompt, detect the object there and crop when its box covers < ref_centred_area
    ref_detection: str = "never"
    ref_centred_area: float = 0.5  # a reference whose detected box covers less than this share is cropped
    crop_scale: float = 1.15  # square crop side / longer box side (the paper code's factor)
    device: str = "cpu"  # torch device for learned backends: "cpu" or "cuda"
    record_timings: bool = True  # False: timings are 0, so identical inputs give byte-identical JSON

    def __post_init__(self) -> None:
        if not self.crop_scale > 0:
            raise ValueError(f"crop_scale must be positive, got {self.crop_scale}")
        if self.ref_detection not in ("auto", "never"):
            raise ValueError(f"unknown ref_detection {self.ref_detection!r}; valid: auto, never")
        if not 0 < self.ref_centred_area <= 1:
            raise ValueError(f"ref_centred_area must be in (0, 1], got {self.ref_centred_area}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"unknown device {self.device!r}; valid: cpu, cuda, cuda:N")
