"""The public API: ``Estimator.from_pretrained(...)(ref, query, ...) -> PoseResult``.

An estimate runs the pipeline's stages in order: read both images (:mod:`dvmcli.inputs`), find
the boxes (:mod:`dvmcli.detect`), crop (:mod:`dvmcli.crop`), estimate the rotation
(:mod:`dvmcli.rotation`) and the translation (:mod:`dvmcli.translation`), and answer a
:class:`~dvmcli.pose.PoseResult`.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from dvmcli.config import EstimatorConfig
from dvmcli.crop import crop_square, square_box
from dvmcli.detect import Detection, check_box_in_image
from dvmcli.detect.choice import Detectors
from dvmcli.errors import InputError
from dvmcli.inputs import Pair, ReferenceCache, read_pair
from dvmcli.io.pairs import parse_box, parse_rotation
from dvmcli.multi import estimate_multi
from dvmcli.pose import ImageLike, PoseResult, Reference
from dvmcli.rotation import RotationBackend, crop_size, get_rotation_backend
from dvmcli.translation import estimate_translation

__all__ = ["Estimator", "PoseResult", "Reference"]


class Estimator:
    """Detect, crop, estimate rotation and translation for (reference, query) pairs.

    Build with :meth:`from_pretrained`; call with two images (paths or ``(H, W, 3)`` uint8 RGB
    arrays). Pairs that share a reference reuse its image, crops and box (:mod:`dvmcli.inputs`).
    """

    def __init__(self, config: EstimatorConfig, rotation_backend: RotationBackend) -> None:
        self.config = config
        self.rotation = rotation_backend
        self.detectors = Detectors(config)
        self.references = ReferenceCache()

    @classmethod
    def from_pretrained(
        cls, weights: str | None = None, config: EstimatorConfig | None = None, **overrides: Any
    ) -> Estimator:
        """Make an estimator; ``overrides`` replace fields of ``config`` (e.g. ``rotation="matching"``).

        Raises:
            ValueError: an unknown backend name (the message lists valid names).
            WeightsError: weights missing, corrupt or unsafe.
        """
        config = replace(config or EstimatorConfig(), **overrides)
        if weights is not None:
            config = replace(config, weights=weights)
        if config.device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"device {config.device!r}: no CUDA device is available here (use --device cpu)")
        backend = get_rotation_backend(config.rotation, weights=config.weights, features=config.features,
                                       fallback=config.fallback, precision=config.precision,
                                       device=config.device)  # fmt: skip
        est = cls(config, backend)
        est.detector()  # fail early on bad names and options
        return est

    def detector(self, name: str | None = None):
        """The detector ``name`` (default: the one that finds query boxes), built on first use."""
        return self.detectors(name or self.detectors.default)

    def crop(self, image: np.ndarray, xyxy, scale: float | None = None, side: int | None = None):
        """The rotation backend's square crop around the box ``xyxy`` (image pixels), at the side
        the backend wants for that object (or ``side`` px): ``(S, S, 3)`` and its
        :class:`~dvmcli.crop.CropParams`. ``scale`` enlarges the box's longer side (default
        ``config.crop_scale``)."""
        scale = self.config.crop_scale if scale is None else scale
        if side is None:
            side = crop_size(self.rotation, square_box(xyxy, scale)[2])
        return crop_square(image, xyxy, side, scale)

    def __call__(self, ref: ImageLike, query: ImageLike, *, prompt: str | None = None, K: Any = None,
                 K_ref: Any = None, bbox: Any = None, ref_bbox: Any = None, ref_rotation: Any = None,
                 ref_depth: float | None = None, id: str = "pair") -> PoseResult:  # fmt: skip
        """Estimate the pose of the object in ``query`` relative to ``ref``.

        ``ref``, ``query``: image paths or ``(H, W, 3)`` uint8 RGB arrays; ``prompt``: text naming
        the object; ``K``, ``K_ref``: intrinsics in any form :func:`dvmcli.io.parse_K` accepts
        (default focal ``max(w, h)`` at the image centre, with a warning); ``bbox``, ``ref_bbox``:
        ``x0,y0,x1,y1`` pixels (no query box: detect; no reference box: the reference is an
        object-centred crop); ``ref_rotation``: ``(3, 3)`` R_r (object -> reference camera), to
        report R_q; ``ref_depth``: the reference object's depth (any unit), for a metric translation.
        """
        t0 = time.perf_counter()
        warnings: list[str] = []
        if prompt is not None and not str(prompt).strip():
            raise InputError("prompt is empty; give a short description of the object or leave it out")
        if ref_depth is not None and not (np.isfinite(ref_depth) and ref_depth > 0):
            raise InputError(f"ref_depth must be a positive number, got {ref_depth}")
        pair = read_pair(self.references, ref, query, K, K_ref, warnings)
        R_r = parse_rotation(ref_rotation) if ref_rotation is not None else None
        td = time.perf_counter()
        rbox, box, detector = self._detect(pair, prompt, bbox, ref_bbox, warnings)
        tr = time.perf_counter()
        dR, confidence, source, stage, evidence = self._rotate(pair, rbox, box, warnings)
        if box.source == "detector" and box.calibrated:
            confidence *= box.score  # right only if the box is on the object
        t1 = time.perf_counter()
        trans = estimate_translation(box.xyxy, pair.K, rbox.xyxy, pair.K_ref, ref_depth)
        if ref_depth is not None and box.source == "full-image":
            warnings.append("depth from box ratio is unreliable without a query box")
        timings = {"detect": (tr - td) * 1e3, "rotation": (t1 - tr) * 1e3,
                   "total": (time.perf_counter() - t0) * 1e3}  # fmt: skip
        model = {"rotation": self.rotation.name, "weights": self.rotation.weights_name,
                 "sha256": self.rotation.sha256, "detector": detector}  # fmt: skip
        if source is not None:
            model["rotation_source"] = source
        return PoseResult(
            id=str(id), ref=pair.ref_name, query=pair.query_name, delta_R=dR,
            query_rotation=None if R_r is None else dR @ R_r,
            translation=trans, bbox=box, ref_bbox=rbox, confidence=confidence,
            timings_ms=timings if self.config.record_timings else dict.fromkeys(timings, 0.0),
            model=model, K=pair.K, K_ref=pair.K_ref, ref_rotation=R_r, warnings=tuple(warnings),
            stage=stage, evidence=evidence,
        )  # fmt: skip

    def _detect(
        self, pair: Pair, prompt, bbox, ref_bbox, warnings: list[str]
    ) -> tuple[Detection, Detection, str]:
        """The reference's box, then the query's (a detector ranks query proposals against the
        reference), and the name of what gave the query box."""
        if ref_bbox is not None:
            rh, rw = pair.ref.shape[:2]
            xyxy = check_box_in_image(parse_box(ref_bbox, "ref_bbox"), rw, rh, "ref_bbox")
            rbox = Detection(xyxy, 1.0, None, "given")
        else:
            rbox = self.detectors.reference_box(pair.ref, prompt, self.references, warnings)
        if bbox is not None:
            detector = "given"
            box = self.detector(detector)(pair.query, box=parse_box(bbox, "bbox"))
        else:
            detector = self.detectors.default
            ref_xyxy = None if rbox.source == "full-image" else rbox.xyxy
            box = self.detector(detector)(
                pair.query, prompt=prompt, reference=pair.ref, reference_box=ref_xyxy
            )
            warnings.extend(box.warnings)
        if box.source == "full-image":
            warnings.append("no query box: the whole query image was used as the object crop")
        return rbox, box, detector

    def _rotate(self, pair: Pair, rbox: Detection, box: Detection, warnings: list[str]):
        """Crops and the rotation backend: ``(delta_R (3, 3), confidence, source, stage, evidence)``,
        ``delta_R`` finite always (:class:`~dvmcli.rotation.base.RotationEstimate`)."""
        ref_crop, ref_cp = self.references.crop(pair.ref, rbox.xyxy, self.config.crop_scale, self.crop)
        q_crop, q_cp = self.crop(pair.query, box.xyxy)
        kw = {}
        if getattr(self.rotation, "takes_full_size", False):

            def full_size():
                # The same boxes cut again at the backend's full size (for a small object's second look).
                side = self.rotation.input_size
                (r, r_params), (q, q_params) = (
                    self.crop(pair.ref, rbox.xyxy, side=side),
                    self.crop(pair.query, box.xyxy, side=side),
                )
                return r, q, r_params.crop_K(pair.K_ref), q_params.crop_K(pair.K)

            kw["full_size"] = full_size
        est = self.rotation(ref_crop, q_crop, ref_cp.crop_K(pair.K_ref), q_cp.crop_K(pair.K), **kw)
        warnings.extend(est.warnings)
        dR = np.asarray(est.delta_R, dtype=np.float64)
        confidence = float(est.confidence) if np.isfinite(est.confidence) else 0.0
        if not np.all(np.isfinite(dR)):
            dR, confidence = np.eye(3), 0.0
            warnings.append("rotation backend returned non-finite values; identity reported")
        return dR, confidence, est.source, est.stage or est.source or self.rotation.name, est.evidence

    def estimate_multi(self, refs: list[Reference], query: ImageLike, **kwargs: Any) -> PoseResult:
        """Pose of the query from several references with known rotations, averaged; keywords as
        :func:`dvmcli.multi.estimate_multi` (``prompt``, ``K``, ``bbox``, ``id``, ``average``)."""
        return estimate_multi(self, refs, query, **kwargs)
