"""The public API: ``Estimator.from_pretrained(...)(ref, query, ...) -> PoseResult``."""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dvmcli.config import EstimatorConfig
from dvmcli.crop import crop_square, square_box
from dvmcli.detect import Detection, check_box_in_image, get_detector
from dvmcli.errors import InputError
from dvmcli.geometry import (
    average_rotations_6d,
    average_rotations_chordal,
    geodesic_angle_deg,
    matrix_to_quaternion,
)
from dvmcli.io.images import load_image
from dvmcli.io.intrinsics import default_K, parse_K
from dvmcli.io.pairs import parse_box, parse_rotation
from dvmcli.rotation import RotationBackend, crop_size, get_rotation_backend
from dvmcli.translation import TranslationEstimate, estimate_translation

__all__ = ["Estimator", "PoseResult", "Reference"]

ImageLike = str | Path | np.ndarray


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


@dataclass(frozen=True)
class PoseResult:
    """The pose of the object in the query relative to the reference.

    Frames: OpenCV cameras; ``delta_R`` ``(3,3)`` maps reference-camera
    coordinates to query-camera coordinates, ``R_q = delta_R @ R_r``.
    """

    id: str  # pair id
    ref: str  # reference image (path, or "<array>")
    query: str  # query image
    delta_R: np.ndarray  # (3,3) relative rotation, reference camera -> query camera
    query_rotation: np.ndarray | None  # (3,3) R_q, object -> query camera, if R_r was given
    translation: TranslationEstimate  # query object centre, query camera frame
    bbox: Detection  # query box, query pixels
    ref_bbox: Detection  # reference box, reference pixels
    confidence: float  # in [0, 1]: the rotation's, times the box's score where a calibrated detector found it
    timings_ms: dict[str, float]  # detect, rotation, total
    model: dict[str, Any]  # rotation, weights, sha256, detector
    K: np.ndarray  # (3,3) query intrinsics used
    K_ref: np.ndarray  # (3,3) reference intrinsics used
    ref_rotation: np.ndarray | None = None  # (3,3) R_r as given
    warnings: tuple[str, ...] = field(default=())
    stage: str | None = None  # what produced delta_R: "xfeat", "aliked-n16", "identity", "dvmnet", ...
    evidence: dict | None = None  # what the rotation stages saw, and why each ran or stopped

    @property
    def angle_deg(self) -> float:
        """Rotation angle of ``delta_R``, degrees."""
        R = torch.as_tensor(self.delta_R, dtype=torch.float64)
        return float(geodesic_angle_deg(R, torch.eye(3, dtype=torch.float64)))

    def to_dict(self) -> dict:
        """The contract's result JSON object."""
        q = matrix_to_quaternion(torch.as_tensor(self.delta_R, dtype=torch.float64)).numpy()
        t = self.translation
        return {
            "id": self.id,
            "ref": self.ref,
            "query": self.query,
            "rotation": {
                "matrix": _floats(self.delta_R),
                "quaternion_xyzw": _floats(q),
                "angle_deg": self.angle_deg,
                "query_rotation": None if self.query_rotation is None else _floats(self.query_rotation),
                "stage": self.stage,
                "evidence": self.evidence,
            },
            "translation": {
                "direction": _floats(t.direction),
                "vector": None if t.vector is None else _floats(t.vector),
                "depth": t.depth,
                "center_px": [float(c) for c in t.center_px],
            },
            "bbox": self.bbox.to_dict(),
            "ref_bbox": self.ref_bbox.to_dict(),
            "confidence": float(min(max(self.confidence, 0.0), 1.0)),
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            "model": dict(self.model),
            "warnings": list(self.warnings),
            "error": None,
            "K": _floats(self.K),
            "K_ref": _floats(self.K_ref),
            "ref_rotation": None if self.ref_rotation is None else _floats(self.ref_rotation),
        }


@dataclass(frozen=True)
class Reference:
    """One reference view for :meth:`Estimator.estimate_multi`."""

    image: ImageLike  # path or (H, W, 3) uint8 RGB
    rotation: Any  # (3,3) R_r, object -> this reference camera (needed to combine references)
    bbox: Any = None  # object box in this image, xyxy px; None: the image is an object crop
    K: Any = None  # intrinsics of this image; None: as the query's when sizes match, else default
    depth: float | None = None  # object depth in this view, for a metric translation


def _image(x: ImageLike, what: str) -> tuple[np.ndarray, str]:
    if isinstance(x, np.ndarray):
        if x.ndim != 3 or x.shape[2] != 3 or x.dtype != np.uint8:
            raise InputError(f"{what}: expected an (H, W, 3) uint8 RGB array, got {x.shape} {x.dtype}")
        return x, "<array>"
    return load_image(x), str(x)


@dataclass(frozen=True)
class _Pair:
    """The two images of one estimate, read, with their intrinsics."""

    ref: np.ndarray  # (H, W, 3) uint8 RGB
    ref_name: str  # path, or "<array>"
    query: np.ndarray  # (H, W, 3) uint8 RGB
    query_name: str
    K: np.ndarray  # (3, 3) query intrinsics
    K_ref: np.ndarray  # (3, 3) reference intrinsics


# Which detector takes which option, and the flag that sets it (an option a detector ignores is an error).
DETECTOR_OPTIONS = {
    "lite": frozenset({"ranking", "weights", "second_stage", "match_check"}),
    "foundation": frozenset({"ranking", "proposals", "ranker"}),
}
OPTION_FLAGS = {"ranking": "--ranking", "weights": "--detector-weights", "proposals": "--proposal-model",
                "ranker": "--ranker-model", "second_stage": "--second-stage",
                "match_check": "--match-check"}  # fmt: skip


class Estimator:
    """Detect, crop, estimate rotation and translation for (reference, query) pairs.

    Build with :meth:`from_pretrained`; call with two images (paths or
    ``(H, W, 3)`` uint8 RGB arrays).
    """

    def __init__(self, config: EstimatorConfig, rotation_backend: RotationBackend) -> None:
        self.config = config
        self.rotation = rotation_backend
        self._detectors: dict[str, Any] = {}
        # The latest reference found from a prompt: (key, box, warning or None). Pairs that
        # share a reference (dvm batch and eval run them together) detect it once.
        self._ref_box: tuple[tuple, Detection, str | None] | None = None
        # The latest reference read from a file, and its crops by (box, scale): pairs that share a
        # reference (dvm batch and eval run them together) decode and cut it once.
        self._ref_file: tuple[tuple, np.ndarray, dict] | None = None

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
        backend = get_rotation_backend(
            config.rotation,
            weights=config.weights,
            features=config.features,
            fallback=config.fallback,
            precision=config.precision,
            device=config.device,
        )
        est = cls(config, backend)
        est._detector(config.detector or config.default_detector)  # fail early on bad names and options
        return est

    def _detector(self, name: str):
        if name not in self._detectors:
            c = self.config
            given = {"ranking": c.detector_ranking, "weights": c.detector_weights,
                     "proposals": c.proposal_model, "ranker": c.ranker_model,
                     "second_stage": c.detector_second_stage,
                     "match_check": c.detector_match_check}  # fmt: skip
            given = {k: v for k, v in given.items() if v is not None}
            if name != (c.detector or c.default_detector):
                given = {}  # the options belong to the detector the user chose
            takes = DETECTOR_OPTIONS.get(name, frozenset())
            stray = sorted(set(given) - takes)
            if stray:
                flags = ", ".join(OPTION_FLAGS[k] for k in stray)
                users = sorted(n for n, t in DETECTOR_OPTIONS.items() if set(stray) <= t)
                only = ", ".join(users)
                raise InputError(f"{flags} do(es) not apply to the {name!r} detector (only to: {only})")
            self._detectors[name] = get_detector(name, **given)
        return self._detectors[name]

    def crop(self, image: np.ndarray, xyxy, scale: float | None = None):
        """The rotation backend's square crop around the box ``xyxy`` (image pixels), at the side
        the backend wants for that object: ``(S, S, 3)`` and its :class:`~dvmcli.crop.CropParams`.
        ``scale`` enlarges the box's longer side (default ``config.crop_scale``)."""
        scale = self.config.crop_scale if scale is None else scale
        return crop_square(image, xyxy, crop_size(self.rotation, square_box(xyxy, scale)[2]), scale)

    def _reference_box(self, ref_img: np.ndarray, prompt: str | None, warnings: list[str]) -> Detection:
        """The reference's box when none is given: the whole image, unless a prompt finds the
        object in a reference that is not an object-centred crop (its box under
        ``config.ref_centred_area`` of the image)."""
        full = self._detector("full-image")(ref_img)
        name = self.config.detector or self.config.default_detector
        if prompt is None or self.config.ref_detection == "never" or name in ("given", "full-image"):
            return full
        if self._ref_file is not None and self._ref_file[1] is ref_img:
            image_key = self._ref_file[0]  # the file it was read from: no need to hash its pixels
        else:
            digest = hashlib.blake2b(np.ascontiguousarray(ref_img).data, digest_size=16).digest()
            image_key = (ref_img.shape, digest)
        key = (image_key, str(prompt), name)
        if self._ref_box is None or self._ref_box[0] != key:
            self._ref_box = (key, *self._find_reference(ref_img, prompt, name, full))
        box, warning = self._ref_box[1:]
        if warning is not None:
            warnings.append(warning)
        return box

    def _find_reference(self, ref_img: np.ndarray, prompt: str, name: str, full: Detection):
        """``_reference_box``'s answer, uncached: ``(box, warning or None)``."""
        h, w = ref_img.shape[:2]
        det = self._detector(name)(ref_img, prompt=prompt)
        x0, y0, x1, y1 = det.xyxy
        if det.source != "detector" or (x1 - x0) * (y1 - y0) >= self.config.ref_centred_area * w * h:
            return full, None
        warning = (
            f"no ref_bbox: the detector found the object in the reference from the prompt "
            f"({', '.join(f'{v:.0f}' for v in det.xyxy)})"
        )
        return Detection(det.xyxy, det.score, None, "detector"), warning

    def __call__(
        self,
        ref: ImageLike,
        query: ImageLike,
        *,
        prompt: str | None = None,
        K: Any = None,
        K_ref: Any = None,
        bbox: Any = None,
        ref_bbox: Any = None,
        ref_rotation: Any = None,
        ref_depth: float | None = None,
        id: str = "pair",
    ) -> PoseResult:
        """Estimate the pose of the object in ``query`` relative to ``ref``.

        Args:
            ref, query: image paths or ``(H, W, 3)`` uint8 RGB arrays.
            prompt: text naming the object (for text-prompted detectors).
            K, K_ref: intrinsics in any form :func:`dvmcli.io.parse_K` accepts;
                default focal ``max(w, h)`` at the image centre (with a warning).
            bbox, ref_bbox: ``x0,y0,x1,y1`` pixels; missing query box: detect;
                missing reference box: the reference is an object-centred crop.
            ref_rotation: ``(3, 3)`` R_r (object -> reference camera), to report R_q.
            ref_depth: reference object depth (any unit) for a metric translation.
        """
        t0 = time.perf_counter()
        warnings: list[str] = []
        if prompt is not None and not str(prompt).strip():
            raise InputError("prompt is empty; give a short description of the object or leave it out")
        if ref_depth is not None and not (np.isfinite(ref_depth) and ref_depth > 0):
            raise InputError(f"ref_depth must be a positive number, got {ref_depth}")
        pair = self._read_pair(ref, query, K, K_ref, warnings)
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

    def _read_pair(self, ref: ImageLike, query: ImageLike, K: Any, K_ref: Any, warnings: list[str]) -> _Pair:
        """Both images and their intrinsics (defaults said in ``warnings``)."""
        ref_img, ref_name = self._reference_image(ref)
        q_img, q_name = _image(query, "query")
        qh, qw = q_img.shape[:2]
        rh, rw = ref_img.shape[:2]
        Kq = parse_K(K, what="K") if K is not None else None
        Kr = parse_K(K_ref, what="K_ref") if K_ref is not None else None
        if Kq is None:
            Kq = default_K(qw, qh)
            warnings.append(f"no K for the query: assumed focal {Kq[0, 0]:g} px at the image centre")
        if Kr is None:
            if K is not None and (rw, rh) == (qw, qh):
                Kr = Kq
            else:
                Kr = default_K(rw, rh)
                warnings.append(f"no K for the reference: assumed focal {Kr[0, 0]:g} px at the image centre")
        return _Pair(ref_img, ref_name, q_img, q_name, Kq, Kr)

    def _reference_image(self, ref: ImageLike) -> tuple[np.ndarray, str]:
        """``_image(ref)``, from the cache where ``ref`` is the file read last (same path, size and
        modification time)."""
        if isinstance(ref, np.ndarray):
            return _image(ref, "reference")
        try:
            st = Path(ref).stat()
            key = (str(Path(ref).resolve()), st.st_mtime_ns, st.st_size)
        except (OSError, TypeError, ValueError):  # a missing file: load_image says so, in its words
            return _image(ref, "reference")
        if self._ref_file is None or self._ref_file[0] != key:
            img, _ = _image(ref, "reference")
            self._ref_file = (key, img, {})
        return self._ref_file[1], str(ref)

    def _reference_crop(self, ref_img: np.ndarray, xyxy):
        """``self.crop(ref_img, xyxy)``, kept for the cached reference image (a few boxes at most)."""
        cached = self._ref_file
        if cached is None or cached[1] is not ref_img:
            return self.crop(ref_img, xyxy)
        crops = cached[2]
        key = (tuple(float(v) for v in xyxy), self.config.crop_scale)
        if key not in crops:
            if len(crops) >= 4:
                crops.pop(next(iter(crops)))
            crops[key] = self.crop(ref_img, xyxy)
        return crops[key]

    def _detect(
        self, pair: _Pair, prompt, bbox, ref_bbox, warnings: list[str]
    ) -> tuple[Detection, Detection, str]:
        """The reference's box, then the query's (a detector ranks query proposals against the
        reference), and the name of what gave the query box."""
        rh, rw = pair.ref.shape[:2]
        if ref_bbox is not None:
            rbox_xyxy = check_box_in_image(parse_box(ref_bbox, "ref_bbox"), rw, rh, "ref_bbox")
            rbox = Detection(rbox_xyxy, 1.0, None, "given")
        else:
            rbox = self._reference_box(pair.ref, prompt, warnings)
        if bbox is not None:
            detector = "given"
            box = self._detector(detector)(pair.query, box=parse_box(bbox, "bbox"))
        else:
            detector = self.config.detector or self.config.default_detector
            ref_xyxy = None if rbox.source == "full-image" else rbox.xyxy
            box = self._detector(detector)(
                pair.query, prompt=prompt, reference=pair.ref, reference_box=ref_xyxy
            )
            warnings.extend(box.warnings)
        if box.source == "full-image":
            warnings.append("no query box: the whole query image was used as the object crop")
        return rbox, box, detector

    def _rotate(self, pair: _Pair, rbox: Detection, box: Detection, warnings: list[str]):
        """Crops and the rotation backend: ``(delta_R (3, 3), confidence, source, stage, evidence)``,
        ``delta_R`` finite always (:class:`~dvmcli.rotation.base.RotationEstimate`)."""
        ref_crop, ref_cp = self._reference_crop(pair.ref, rbox.xyxy)
        q_crop, q_cp = self.crop(pair.query, box.xyxy)
        est = self.rotation(ref_crop, q_crop, ref_cp.crop_K(pair.K_ref), q_cp.crop_K(pair.K))
        warnings.extend(est.warnings)
        dR = np.asarray(est.delta_R, dtype=np.float64)
        confidence = float(est.confidence) if np.isfinite(est.confidence) else 0.0
        if not np.all(np.isfinite(dR)):
            dR, confidence = np.eye(3), 0.0
            warnings.append("rotation backend returned non-finite values; identity reported")
        return dR, confidence, est.source, est.stage or est.source or self.rotation.name, est.evidence

    def estimate_multi(
        self,
        refs: list[Reference],
        query: ImageLike,
        *,
        prompt: str | None = None,
        K: Any = None,
        bbox: Any = None,
        id: str = "pair",
        average: str = "6d",
    ) -> PoseResult:
        """Pose of the query from several references with known rotations.

        Each reference ``k`` gives ``R_q^k = delta_R_k R_r^k``; these are averaged
        (``average="6d"``: the paper's mean of 6D representations, weighted by
        confidence; ``"chordal"``: the chordal L2 mean). The result's ``delta_R``
        is relative to the first reference, ``delta_R = R_q R_r1^T``.
        """
        if not refs:
            raise InputError("no reference given")
        if average not in ("6d", "chordal"):
            raise ValueError(f"unknown rotation average {average!r}; valid: 6d, chordal")
        if any(r.rotation is None for r in refs):
            raise InputError(
                "several references need each reference's rotation (--ref-rotation per reference)"
            )
        q_img, q_name = _image(query, "query")  # read once, not once per reference
        parts = [
            self(r.image, q_img, prompt=prompt, K=K, K_ref=r.K, bbox=bbox, ref_bbox=r.bbox,
                 ref_rotation=r.rotation, ref_depth=r.depth, id=id)
            for r in refs
        ]  # fmt: skip
        parts = [replace(p, query=q_name) for p in parts]
        if len(parts) == 1:
            return parts[0]
        Rq = torch.as_tensor(np.stack([p.query_rotation for p in parts]), dtype=torch.float64)
        w = torch.tensor([max(p.confidence, 1e-3) for p in parts], dtype=torch.float64)
        mean = (average_rotations_6d if average == "6d" else average_rotations_chordal)(Rq, w).numpy()
        first = parts[0]
        spread = float(geodesic_angle_deg(Rq, torch.as_tensor(mean).expand_as(Rq)).max())
        warnings = [*first.warnings, f"query rotation averaged over {len(parts)} references ({average} mean)"]
        if spread > 45:
            warnings.append(f"references disagree by up to {spread:.0f} deg; rotation unreliable")
        timings = {k: sum(p.timings_ms[k] for p in parts) for k in first.timings_ms}
        return replace(
            first,
            delta_R=mean @ first.ref_rotation.T,
            query_rotation=mean,
            confidence=float(np.mean([p.confidence for p in parts])) * (0.5 if spread > 45 else 1.0),
            timings_ms=timings,
            warnings=tuple(warnings),
        )
