"""Object detection in the query (and reference) image: a registry of backends.

A detector is called as ``detector(image, prompt=..., reference=...,
reference_box=...)`` with ``image`` ``(H, W, 3)`` uint8 RGB (the reference
too, with its object box or None for an object-centred crop) and returns a
:class:`Detection` in that image's pixels. Built-in backends: ``given``,
``full-image``, ``lite`` (:mod:`dvmcli.detect.lite`, the default) and
``foundation`` (:mod:`dvmcli.detect.foundation`: OWLv2 / GroundingDINO and
DINOv2 from local files). Add a
backend by decorating a factory with ``@DETECTORS.register("name")``.
"""

from __future__ import annotations

from dvmcli.detect.base import DETECTORS, Detection, Detector, FullImage, GivenBox, check_box_in_image

__all__ = [
    "DETECTORS", "Detection", "Detector", "FullImage", "GivenBox", "check_box_in_image", "get_detector",
    "register_builtin_backends",
]  # fmt: skip


def register_builtin_backends() -> None:
    """Import the learned backends so that they register themselves (torch, weights: on demand)."""
    from dvmcli.detect import foundation, lite  # noqa: F401


def get_detector(name: str, **kwargs) -> Detector:
    """Instantiate the detector registered as ``name`` (ValueError lists valid names)."""
    register_builtin_backends()
    return DETECTORS.create(name, **kwargs)
