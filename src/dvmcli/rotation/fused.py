"""The `fused` rotation backend, the default: the learned matcher where its calibrated
confidence says it is reliable; otherwise a fallback, the identity with confidence 0
unless asked for one of the network's answers.

Why this order: the matcher (learned features, two-view geometry) is exact when it
holds (median errors of a few degrees on real photos) and its inlier count says when
it holds. The bundled network is coarse: worse than the identity on near views,
better on distant ones. Two network fallbacks exist (``FusionConfig.fallback``):

- ``"network"``: the network alone. On the synth validation split no gate on its
  angle (60-170 deg, with or without its confidence) kept it from being worse than
  the identity on pairs 30-60 deg apart.
- ``"matches"``: the network with the matcher's tentative matches lifted into its
  voxel frame and added to the WCV solve where they agree in 3-D
  (:mod:`dvmcli.rotation.lifting`). Better than the network alone on near views,
  but on unseen test-split objects still worse than the identity at 0-30 and
  30-60 deg, and on the real sets no better than the identity where it answers
  (README, "Matches inside the network").

So the default fallback is the identity, until weights that pass that check are
bundled.

Frames as every backend: ``delta_R`` maps reference-camera coordinates to
query-camera coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from dvmcli.errors import InputError
from dvmcli.geometry import geodesic_angle_deg
from dvmcli.rotation.base import ROTATIONS, RotationEstimate

__all__ = ["FALLBACKS", "FusedRotation", "FusionConfig", "fuse"]

FALLBACKS = ("identity", "matches", "network")


@dataclass(frozen=True)
class FusionConfig:
    """When each source answers (chosen on synth validation splits of train-split objects)."""

    # The matcher answers at or above this calibrated confidence. 0.25: on 800 textured
    # validation pairs (128 and 384 px) every threshold from 0.1 to 0.6 was better than
    # the identity at 0-30 and 30-60 deg, 0.1 and 0.25 had the lowest mean (95.5 deg,
    # identity 98.0), and the larger answers fewer pairs at equal error
    # (scripts/probes/choose_matcher_threshold.py).
    matcher_confidence: float = 0.25
    # Below it: "identity" (confidence 0), "network" (the voxel network alone) or "matches"
    # (the network with the matcher's 3-D-consistent matches lifted into WCV; the identity
    # when too few agree). "identity" is the default: neither network answer beat it on
    # near views of unseen objects and real photos (module docstring).
    fallback: str = "identity"
    network_min_angle_deg: float = 0.0  # the network answers only at or above this angle
    network_min_confidence: float = 0.0  # ... and only at or above this (its own, unscaled) confidence
    network_confidence_scale: float = 0.5  # the network's confidence is scaled by this (it is coarse)

    def __post_init__(self) -> None:
        if self.fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {self.fallback!r}; valid names: {', '.join(FALLBACKS)}")


def _network_angle_deg(R: np.ndarray) -> float:
    R = torch.as_tensor(R, dtype=torch.float64)
    return float(geodesic_angle_deg(R, torch.eye(3, dtype=torch.float64)))


def fuse(matched: RotationEstimate, network: RotationEstimate | None, cfg: FusionConfig) -> RotationEstimate:
    """Pick the answer from the two estimates (``network`` None: not run), with its source, the
    stage that answered and the matcher's evidence beside the threshold it was held to."""
    evidence = dict(matched.evidence or {})
    evidence["fused"] = {"matcher_confidence": round(float(matched.confidence), 6),
                         "threshold": cfg.matcher_confidence, "fallback": cfg.fallback}  # fmt: skip
    if matched.confidence >= cfg.matcher_confidence:
        return RotationEstimate(matched.delta_R, matched.confidence, matched.warnings, "matching",
                                matched.stage or "matching", evidence)  # fmt: skip
    use_network = network is not None and cfg.fallback != "identity"
    if cfg.fallback == "matches" and network is not None and network.source != "dvmnet+matches":
        why = "too few matches agree in 3-D with the voxel network"
    elif use_network and _network_angle_deg(network.delta_R) < cfg.network_min_angle_deg:
        why = "the network saw a small rotation"
    elif use_network and network.confidence < cfg.network_min_confidence:
        why = f"the network's confidence {network.confidence:.2f} < {cfg.network_min_confidence}"
    elif use_network:
        how = "the coarse voxel network"
        if cfg.fallback == "matches":
            how = "the voxel network with the matches that agree with it"
        return RotationEstimate(
            network.delta_R,
            network.confidence * cfg.network_confidence_scale,
            (f"feature matching was unreliable; rotation from {how}", *network.warnings),
            network.source or "dvmnet",
            network.source or "dvmnet",
            evidence,
        )
    else:
        why = "the fallback is the identity (--fallback network or matches asks the voxel network)"
    evidence["fused"]["why_fallback"] = why
    return RotationEstimate(
        np.eye(3),
        0.0,
        (f"feature matching was unreliable and {why}; identity reported",),
        "identity",
        "identity",
        evidence,
    )


@ROTATIONS.register("fused")
class FusedRotation:
    """Default: learned matching where reliable, else the fallback (the identity by default)."""

    name = "fused"
    # --weights names the network's weights, so it needs a network fallback (checked below).
    accepts = frozenset({"features", "weights", "fallback", "precision"})
    takes_full_size = True  # its call takes ``full_size`` (the matcher's second pass for small objects)

    def __init__(
        self,
        weights: str | None = None,
        features: str | None = None,
        device: str = "cpu",
        fusion: FusionConfig | None = None,
        fallback: str | None = None,
        precision: str | None = None,
        **_: object,
    ) -> None:
        from dvmcli.rotation.dvmnet import DVMNetRotation
        from dvmcli.rotation.matching import FeatureMatching

        self.fusion = fusion or FusionConfig()
        if fallback is not None:
            self.fusion = replace(self.fusion, fallback=fallback)
        if weights is not None and self.fusion.fallback == "identity":
            raise InputError(
                "--weights names the voxel network's weights, which the fused backend runs only with "
                "--fallback network or --fallback matches"
            )
        self.matcher = FeatureMatching(features=features, precision=precision)
        self.network = None
        self.input_size = self.matcher.input_size  # the network's crop is resized from this one
        self.weights_name, self.sha256 = self.matcher.weights_name, self.matcher.sha256
        if self.fusion.fallback != "identity":
            self.network = DVMNetRotation(weights=weights, device=device)
            self.weights_name = f"{self.network.weights_name}+{self.matcher.weights_name}"
            self.sha256 = self.network.sha256  # of the learned network; the matcher's are in `dvm info`

    def clear_cache(self) -> None:
        """Forget the matcher's cached crop features."""
        self.matcher.clear_cache()

    def crop_size(self, side_px: float) -> int:
        """The matcher's crop side for an object square of ``side_px`` image pixels."""
        return self.matcher.crop_size(side_px)

    def _network(self, ref_crop, query_crop, K_ref, K_query, matches=None) -> RotationEstimate:
        n = self.network.input_size
        # Corner-origin pixels: resizing by s scales K's first two rows and the matches exactly.
        # The two crops may differ in size (the matcher sizes each by its object).
        s_r, s_q = n / ref_crop.shape[0], n / query_crop.shape[0]
        small = [cv2.resize(c, (n, n), interpolation=cv2.INTER_AREA) for c in (ref_crop, query_crop)]
        if matches is not None:
            matches = (matches[0] * s_r, matches[1] * s_q)
        K_r, K_q = np.diag([s_r, s_r, 1.0]) @ K_ref, np.diag([s_q, s_q, 1.0]) @ K_query
        return self.network(small[0], small[1], K_r, K_q, matches=matches)

    def __call__(self, ref_crop, query_crop, K_ref, K_query, full_size=None) -> RotationEstimate:
        """``full_size``: the matcher's second pass for small objects
        (:meth:`dvmcli.rotation.matching.FeatureMatching.estimate`)."""
        matched, pts = self.matcher.estimate(ref_crop, query_crop, K_ref, K_query, full_size)
        network = None
        if self.network is not None and matched.confidence < self.fusion.matcher_confidence:
            use = pts if self.fusion.fallback == "matches" else None
            network = self._network(ref_crop, query_crop, K_ref, K_query, use)
        return fuse(matched, network, self.fusion)
