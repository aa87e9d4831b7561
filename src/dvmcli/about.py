"""What is installed: versions, backends and the pretrained files (`dvm info`, `GET /v1/info`)."""

from __future__ import annotations

__all__ = ["describe_installation"]


def describe_installation() -> dict:
    """Versions of dvmcli and its main libraries, every registered backend and each pretrained
    file with its path and sha256 (JSON-ready)."""
    import platform

    import cv2
    import numpy
    import torch

    from dvmcli import __version__
    from dvmcli.detect import DETECTORS
    from dvmcli.detect import register_builtin_backends as register_detectors
    from dvmcli.features import EXTRACTORS, MATCHERS
    from dvmcli.features import register_builtin_backends as register_features
    from dvmcli.features.sources import describe_sources
    from dvmcli.rotation import ROTATIONS, register_builtin_backends
    from dvmcli.weights import bundled_weights, sha256_file

    register_builtin_backends()
    register_features()
    register_detectors()
    return {
        "dvmcli": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "opencv": cv2.__version__,
        "cuda_available": torch.cuda.is_available(),
        "rotation_backends": ROTATIONS.describe(),
        "detectors": DETECTORS.describe(),
        "feature_extractors": EXTRACTORS.describe(),
        "feature_matchers": MATCHERS.describe(),
        "feature_weights": describe_sources(),
        "weights": {n: {"path": str(p), "sha256": sha256_file(p)} for n, p in bundled_weights().items()},
    }
