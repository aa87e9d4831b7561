"""An estimate's inputs: both images read (the reference once while it stays the same), their
intrinsics, the reference's crops and, where none is given, its box.

Pairs that share a reference (`dvm batch` and `dvm eval` run them together) decode it, cut it and
find it from the prompt once: :class:`ReferenceCache` keeps the latest reference file, its crops
by box and scale, and the latest box found from a prompt.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvmcli.detect import Detection
from dvmcli.errors import InputError
from dvmcli.io.images import load_image
from dvmcli.io.intrinsics import default_K, parse_K
from dvmcli.pose import ImageLike

__all__ = ["Pair", "ReferenceCache", "read_image", "read_pair"]


def read_image(x: ImageLike, what: str) -> tuple[np.ndarray, str]:
    """``(H, W, 3)`` uint8 RGB and its name (the path, or ``"<array>"``)."""
    if isinstance(x, np.ndarray):
        if x.ndim != 3 or x.shape[2] != 3 or x.dtype != np.uint8:
            raise InputError(f"{what}: expected an (H, W, 3) uint8 RGB array, got {x.shape} {x.dtype}")
        return x, "<array>"
    return load_image(x), str(x)


@dataclass(frozen=True)
class Pair:
    """The two images of one estimate, read, with their intrinsics."""

    ref: np.ndarray  # (H, W, 3) uint8 RGB
    ref_name: str  # path, or "<array>"
    query: np.ndarray  # (H, W, 3) uint8 RGB
    query_name: str
    K: np.ndarray  # (3, 3) query intrinsics
    K_ref: np.ndarray  # (3, 3) reference intrinsics


class ReferenceCache:
    """The latest reference read from a file (its crops by box and scale) and the latest reference
    box found from a prompt."""

    def __init__(self) -> None:
        # (path, mtime, size), the image, its crops by (box, scale)
        self._file: tuple[tuple, np.ndarray, dict] | None = None
        self._box: tuple[tuple, Detection, str | None] | None = None  # (key, box, warning or None)

    def image(self, ref: ImageLike) -> tuple[np.ndarray, str]:
        """:func:`read_image` of ``ref``, from the cache where ``ref`` is the file read last (same
        path, size and modification time)."""
        if isinstance(ref, np.ndarray):
            return read_image(ref, "reference")
        try:
            st = Path(ref).stat()
            key = (str(Path(ref).resolve()), st.st_mtime_ns, st.st_size)
        except (OSError, TypeError, ValueError):  # a missing file: load_image says so, in its words
            return read_image(ref, "reference")
        if self._file is None or self._file[0] != key:
            img, _ = read_image(ref, "reference")
            self._file = (key, img, {})
        return self._file[1], str(ref)

    def crop(self, ref_img: np.ndarray, xyxy, scale: float, cut: Callable[[np.ndarray, Any], Any]):
        """``cut(ref_img, xyxy)``, kept for the cached reference image (a few boxes at most);
        ``scale`` is the crop scale ``cut`` applies (part of the key)."""
        cached = self._file
        if cached is None or cached[1] is not ref_img:
            return cut(ref_img, xyxy)
        crops = cached[2]
        key = (tuple(float(v) for v in xyxy), scale)
        if key not in crops:
            if len(crops) >= 4:
                crops.pop(next(iter(crops)))
            crops[key] = cut(ref_img, xyxy)
        return crops[key]

    def box(self, ref_img: np.ndarray, prompt: str, detector: str,
            find: Callable[[], tuple[Detection, str | None]]) -> tuple[Detection, str | None]:  # fmt: skip
        """``find()`` (the reference's box from the prompt and its warning), unless the same image,
        prompt and detector were asked last."""
        if self._file is not None and self._file[1] is ref_img:
            image_key = self._file[0]  # the file it was read from: no need to hash its pixels
        else:
            digest = hashlib.blake2b(np.ascontiguousarray(ref_img).data, digest_size=16).digest()
            image_key = (ref_img.shape, digest)
        key = (image_key, str(prompt), detector)
        if self._box is None or self._box[0] != key:
            self._box = (key, *find())
        return self._box[1], self._box[2]


def read_pair(cache: ReferenceCache, ref: ImageLike, query: ImageLike, K: Any, K_ref: Any,
              warnings: list[str]) -> Pair:  # fmt: skip
    """Both images and their intrinsics (defaults said in ``warnings``); the reference through ``cache``."""
    ref_img, ref_name = cache.image(ref)
    q_img, q_name = read_image(query, "query")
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
    return Pair(ref_img, ref_name, q_img, q_name, Kq, Kr)
