"""The `dvmnet` rotation backend: the deep voxel matching network on two crops."""

from __future__ import annotations

import math

import numpy as np
import torch

from dvmcli.crop import crop_frame_rotation
from dvmcli.rotation.base import ROTATIONS, RotationEstimate
from dvmcli.rotation.checkpoint import load_model
from dvmcli.rotation.lifting import LiftConfig, lift_pixels, lifted_inliers, solve_with_matches
from dvmcli.rotation.network import normalise_images

__all__ = ["DEFAULT_WEIGHTS", "DVMNetRotation", "network_confidence"]

DEFAULT_WEIGHTS = "dvmnet-lite-wip"  # bundled name of the shipped CPU model


def network_confidence(out: dict, i: int = 0) -> float:
    """Confidence in [0, 1] from the network itself: how peaked the soft
    assignment is where the voxel weights put their mass (1 - normalised
    weighted entropy)."""
    w = out["voxel_weight"][i].double()
    ent = out["assign_entropy"][i].double()
    L = ent.shape[-1]
    mass = w.sum()
    if not torch.isfinite(mass) or mass <= 0:
        return 0.0
    h = float((w * ent).sum() / mass) / math.log(L)
    return float(np.clip(1.0 - h, 0.0, 1.0))


@ROTATIONS.register("dvmnet")
class DVMNetRotation:
    """DVMNet++ deep voxel matching (weights: bundled 'dvmnet-lite-wip' by default, or a path)."""

    name = "dvmnet"
    accepts = frozenset({"weights"})

    def __init__(
        self, weights: str | None = None, device: str = "cpu", lift: LiftConfig | None = None, **_: object
    ) -> None:
        self.model = load_model(weights or DEFAULT_WEIGHTS, device=device)
        self.lift = lift or LiftConfig()
        self.device = device
        self.input_size = self.model.cfg.img_size
        self.weights_name = self.model.weights_name
        self.sha256 = self.model.sha256

    @torch.inference_mode()
    def __call__(self, ref_crop, query_crop, K_ref, K_query, matches=None) -> RotationEstimate:
        """Crops ``(S, S, 3)`` uint8 (``S = input_size``) with their intrinsics ``(3, 3)``.

        ``matches``: optional ``(p_ref, p_query)``, ``(M, 2)`` pixel correspondences in
        these crops (corner origin). The ones consistent in 3-D join the WCV solve
        (:mod:`dvmcli.rotation.lifting`); ``source`` is then ``"dvmnet+matches"``.
        """
        x = torch.from_numpy(np.stack([ref_crop, query_crop]))
        x = normalise_images(x).to(self.device)
        out = self.model(x[:1], x[1:])
        dR_crop = out["rotation"][0].double().cpu().numpy()
        warnings: list[str] = []
        if not np.all(np.isfinite(dR_crop)):
            return RotationEstimate(np.eye(3), 0.0, ("network output was not finite; rotation unknown",))
        source = None
        if matches is not None and "H" in out and len(matches[0]) >= self.lift.min_inliers:
            lifted = self._with_matches(out, dR_crop, matches)
            if lifted is not None:
                dR_crop, source = lifted, "dvmnet+matches"
        # The network works in the crops' virtual cameras; map back to the real ones.
        Rv_r = crop_frame_rotation(K_ref, self.input_size)
        Rv_q = crop_frame_rotation(K_query, self.input_size)
        dR = Rv_q.T @ dR_crop @ Rv_r
        conf = network_confidence(out) if "voxel_weight" in out else 0.5
        if conf < 0.1:
            warnings.append("voxel matching is diffuse; rotation unreliable")
        return RotationEstimate(dR, conf, tuple(warnings), source)

    def _with_matches(self, out: dict, dR_crop: np.ndarray, matches) -> np.ndarray | None:
        """The crop-frame rotation with the consistent lifted matches, or None if too few agree."""
        n, S = self.model.cfg.grid, self.input_size
        a = lift_pixels(matches[0], out["occupancy_src"][0, 0].double().cpu().numpy(), S, n)
        b = lift_pixels(matches[1], out["occupancy_tgt"][0, 0].double().cpu().numpy(), S, n)
        inl = lifted_inliers(a, b, dR_crop, self.lift)
        if inl.sum() < self.lift.min_inliers:
            return None
        H = out["H"][0].double().cpu().numpy()
        return solve_with_matches(H, float(out["voxel_weight"][0].sum()), a, b, inl, self.lift)
