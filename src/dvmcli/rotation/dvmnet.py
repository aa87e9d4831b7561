"""The `dvmnet` rotation backend: the deep voxel matching network on two crops."""

from __future__ import annotations

import math

import numpy as np
import torch

from dvmcli.crop import crop_frame_rotation
from dvmcli.rotation import ROTATIONS, RotationEstimate
from dvmcli.rotation.checkpoint import load_model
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

    def __init__(self, weights: str | None = None, device: str = "cpu", **_: object) -> None:
        self.model = load_model(weights or DEFAULT_WEIGHTS, device=device)
        self.device = device
        self.input_size = self.model.cfg.img_size
        self.weights_name = self.model.weights_name
        self.sha256 = self.model.sha256

    @torch.inference_mode()
    def __call__(self, ref_crop, query_crop, K_ref, K_query) -> RotationEstimate:
        x = torch.from_numpy(np.stack([ref_crop, query_crop]))
        x = normalise_images(x).to(self.device)
        out = self.model(x[:1], x[1:])
        dR_crop = out["rotation"][0].double().cpu().numpy()
        warnings: list[str] = []
        if not np.all(np.isfinite(dR_crop)):
            return RotationEstimate(np.eye(3), 0.0, ("network output was not finite; rotation unknown",))
        # The network works in the crops' virtual cameras; map back to the real ones.
        Rv_r = crop_frame_rotation(K_ref, self.input_size)
        Rv_q = crop_frame_rotation(K_query, self.input_size)
        dR = Rv_q.T @ dR_crop @ Rv_r
        conf = network_confidence(out) if "voxel_weight" in out else 0.5
        if conf < 0.1:
            warnings.append("voxel matching is diffuse; rotation unreliable")
        return RotationEstimate(dR, conf, tuple(warnings))
