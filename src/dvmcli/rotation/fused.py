"""The `fused` rotation backend, the default: the learned matcher where its calibrated
confidence says it is reliable; otherwise the voxel network where it sees a large
rotation (when that branch is on), else the identity with confidence 0.

Why this order: the matcher (xfeat + LighterGlue, two-view geometry) is exact
when it holds (median errors of a few degrees on real photos) and its inlier
count says when it holds. The bundled network is coarse: worse than the
identity on near views, better on distant ones. On the synth validation split
no gate on the network's angle (60-170 deg, with or without its confidence)
kept it from being worse than the identity on pairs 30-60 deg apart, so the
network branch is off by default (``network_min_angle_deg=None``) until
weights that pass that check are bundled; the fallback is then the identity.

Frames as every backend: ``delta_R`` maps reference-camera coordinates to
query-camera coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from dvmcli.geometry import geodesic_angle_deg
from dvmcli.rotation import ROTATIONS, RotationEstimate

__all__ = ["FusedRotation", "FusionConfig", "fuse"]


@dataclass(frozen=True)
class FusionConfig:
    """When each source answers (chosen on the synth validation split)."""

    matcher_confidence: float = 0.5  # the matcher answers at or above this calibrated confidence
    network_min_angle_deg: float | None = None  # the network answers at or above this angle; None: off
    network_confidence_scale: float = 0.5  # the network's confidence is scaled by this (it is coarse)


def _network_angle_deg(R: np.ndarray) -> float:
    R = torch.as_tensor(R, dtype=torch.float64)
    return float(geodesic_angle_deg(R, torch.eye(3, dtype=torch.float64)))


def fuse(matched: RotationEstimate, network: RotationEstimate | None, cfg: FusionConfig) -> RotationEstimate:
    """Pick the answer from the two estimates (``network`` None: not run), with its source."""
    if matched.confidence >= cfg.matcher_confidence:
        return RotationEstimate(matched.delta_R, matched.confidence, matched.warnings, "matching")
    use_network = network is not None and cfg.network_min_angle_deg is not None
    if use_network and _network_angle_deg(network.delta_R) >= cfg.network_min_angle_deg:
        return RotationEstimate(
            network.delta_R,
            network.confidence * cfg.network_confidence_scale,
            ("feature matching was unreliable; rotation from the coarse voxel network", *network.warnings),
            "dvmnet",
        )
    why = "the network saw a small rotation" if use_network else "the network branch is off"
    return RotationEstimate(
        np.eye(3), 0.0, (f"feature matching was unreliable and {why}; identity reported",), "identity"
    )


@ROTATIONS.register("fused")
class FusedRotation:
    """Default: learned matching where reliable, else the identity (network branch off until it helps)."""

    name = "fused"
    # "weights" is not taken from the command line: the network branch is off by default,
    # so weights would be silently unused (API users pass fusion= and weights= together).
    accepts = frozenset({"features"})

    def __init__(
        self,
        weights: str | None = None,
        features: str | None = None,
        device: str = "cpu",
        fusion: FusionConfig | None = None,
        **_: object,
    ) -> None:
        from dvmcli.rotation.dvmnet import DVMNetRotation
        from dvmcli.rotation.matching import FeatureMatching

        self.matcher = FeatureMatching(features=features)
        self.fusion = fusion or FusionConfig()
        self.network = None
        self.input_size = self.matcher.input_size  # the network's crop is resized from this one
        self.weights_name, self.sha256 = self.matcher.weights_name, self.matcher.sha256
        if self.fusion.network_min_angle_deg is not None:
            self.network = DVMNetRotation(weights=weights, device=device)
            self.weights_name = f"{self.network.weights_name}+{self.matcher.weights_name}"
            self.sha256 = self.network.sha256  # of the learned network; the matcher's are in `dvm info`

    def _network(self, ref_crop, query_crop, K_ref, K_query) -> RotationEstimate:
        n = self.network.input_size
        s = n / ref_crop.shape[0]
        # Corner-origin pixels: resizing by s scales K's first two rows exactly.
        A = np.diag([s, s, 1.0])
        small = [cv2.resize(c, (n, n), interpolation=cv2.INTER_AREA) for c in (ref_crop, query_crop)]
        return self.network(small[0], small[1], A @ K_ref, A @ K_query)

    def __call__(self, ref_crop, query_crop, K_ref, K_query) -> RotationEstimate:
        matched = self.matcher(ref_crop, query_crop, K_ref, K_query)
        network = None
        if self.network is not None and matched.confidence < self.fusion.matcher_confidence:
            network = self._network(ref_crop, query_crop, K_ref, K_query)
        return fuse(matched, network, self.fusion)
