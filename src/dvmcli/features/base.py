"""What every feature backend shares: the result types, precision handling and the two
registries. Backends import this module, never the package, so the package can import them
without a circle."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from functools import cache
from typing import Protocol

import numpy as np
import torch

from dvmcli.registry import Registry

__all__ = [
    "EXTRACTORS", "MATCHERS", "PRECISIONS", "DenseFeatures", "Extractor", "Features", "Matcher", "Matches",
    "autocast", "compute_dtype", "native_bf16",
]  # fmt: skip


@dataclass(frozen=True)
class Features:
    """Sparse keypoints of one image."""

    keypoints: np.ndarray  # (N, 2) float64 (x, y) pixels, origin at the top-left pixel corner
    descriptors: torch.Tensor  # (N, D) float32, L2-normalised (SIFT: RootSIFT, also unit norm)
    scores: np.ndarray  # (N,) float32 detector scores, higher is better
    image_size: tuple[int, int]  # (W, H) of the image the keypoints live in, pixels
    extractor: str  # registry name of the extractor that made them
    scales: np.ndarray | None = None  # (N,) keypoint scale in pixels, where the extractor has one

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def strongest(self, k: int) -> Features:
        """The ``k`` highest-scored keypoints (all where there are no more), in their order here;
        ties keep the earlier point."""
        if len(self) <= k:
            return self
        idx = np.sort(np.argsort(-self.scores, kind="stable")[: max(int(k), 0)])
        return Features(
            self.keypoints[idx], self.descriptors[torch.from_numpy(idx)], self.scores[idx], self.image_size,
            self.extractor, None if self.scales is None else self.scales[idx],
        )  # fmt: skip


@dataclass(frozen=True)
class DenseFeatures:
    """A dense descriptor map of one image."""

    descriptors: torch.Tensor  # (D, h, w) float32, unit norm along D
    stride: float  # image pixels per map cell; cell (j, i) covers [i*stride, (i+1)*stride) in x
    image_size: tuple[int, int]  # (W, H) of the image, pixels
    extractor: str  # registry name


@dataclass(frozen=True)
class Matches:
    """Correspondences between two :class:`Features`."""

    idx0: np.ndarray  # (M,) int64 indices into the first image's keypoints
    idx1: np.ndarray  # (M,) int64 indices into the second image's keypoints
    scores: np.ndarray  # (M,) float32 match confidence in [0, 1]
    matcher: str  # registry name

    def __len__(self) -> int:
        return int(self.idx0.shape[0])


class Extractor(Protocol):
    name: str  # registry name
    descriptor_dim: int  # D
    sources: tuple[str, ...]  # names of the weight files it loads (sources.WEIGHT_FILES keys)

    def __call__(self, image: np.ndarray) -> Features: ...

    def dense(self, image: np.ndarray) -> DenseFeatures: ...


class Matcher(Protocol):
    name: str  # registry name
    sources: tuple[str, ...]

    def __call__(self, f0: Features, f1: Features) -> Matches: ...


# "auto": bfloat16 where the CPU computes it natively (AVX512-BF16 or AMX), for XFeat's
# convolutions (one crop size, so oneDNN's per-shape kernels are reused) and for LightGlue on
# pairs of full point budgets (dvmcli.features.matchers); float32 elsewhere. "bf16" forces
# it on both, "fp32" on neither. ALIKED stays float32 (its top-k lost points under autocast).
# Measured in the README ("Speed").
PRECISIONS = ("auto", "fp32", "bf16")


@cache
def native_bf16() -> bool:
    """Whether this CPU has bfloat16 instructions (AVX512-BF16 or AMX tiles)."""
    cpu = getattr(torch, "cpu", None)
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(cpu, n, lambda: False)()) for n in probes)


def compute_dtype(precision: str | None) -> torch.dtype:
    """The dtype a learned feature network computes in for ``precision`` (None: "auto").

    Raises:
        ValueError: an unknown name (the message lists the valid ones).
    """
    precision = precision or "auto"
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; valid names: {', '.join(PRECISIONS)}")
    if precision == "auto":
        return torch.bfloat16 if native_bf16() else torch.float32
    return torch.bfloat16 if precision == "bf16" else torch.float32


def autocast(dtype: torch.dtype):
    """CPU autocast to ``dtype`` (a no-op context for float32)."""
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast("cpu", dtype=dtype)


EXTRACTORS: Registry[Extractor] = Registry("feature extractor")
MATCHERS: Registry[Matcher] = Registry("feature matcher")
