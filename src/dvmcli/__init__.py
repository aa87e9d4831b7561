"""dvmcli: the pose of an unseen object in a query photo from one reference photo.

>>> from dvmcli import Estimator
>>> est = Estimator.from_pretrained(rotation="matching")
>>> result = est("ref.png", "query.png", K="K.json")   # doctest: +SKIP
>>> result.delta_R, result.translation.direction       # doctest: +SKIP
"""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["Estimator", "EstimatorConfig", "PoseResult", "__version__"]


def __getattr__(name: str):
    # Lazy, so `dvm --version` and `import dvmcli` stay fast (torch is heavy).
    if name in ("Estimator", "PoseResult"):
        from dvmcli import api

        return getattr(api, name)
    if name == "EstimatorConfig":
        from dvmcli.config import EstimatorConfig

        return EstimatorConfig
    raise AttributeError(f"module 'dvmcli' has no attribute {name!r}")
