"""Camera intrinsics in every format the contract accepts."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dvmcli.errors import InputError
from dvmcli.io.paths import readable_file

__all__ = ["default_K", "parse_K", "validate_K"]


def default_K(width: int, height: int) -> np.ndarray:
    """The documented fallback: focal ``max(w, h)`` pixels, principal point at the centre."""
    f = float(max(width, height))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def validate_K(K: np.ndarray, what: str = "K") -> np.ndarray:
    """Check a ``(3, 3)`` pinhole matrix: finite, positive focals, last row ``[0, 0, 1]``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"{what}: expected a 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(f"{what}: contains NaN or infinite values")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"{what}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"{what}: last row must be [0, 0, 1] and K[1,0] zero, got {K.tolist()}")
    return K


def _from_numbers(vals: list[float], what: str) -> np.ndarray:
    if len(vals) == 4:
        fx, fy, cx, cy = vals
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    if len(vals) == 9:
        return np.array(vals, dtype=np.float64).reshape(3, 3)
    raise InputError(f"{what}: expected 4 numbers (fx,fy,cx,cy) or 9 (a 3x3 matrix), got {len(vals)}")


def _numbers(seq: Any, what: str) -> list[float]:
    out = []
    for v in seq:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"{what}: expected numbers, got {v!r}")
        out.append(float(v))
    return out


def _from_obj(obj: Any, what: str) -> np.ndarray:
    if isinstance(obj, dict):
        if all(k in obj for k in ("fx", "fy", "cx", "cy")):
            return _from_numbers(_numbers([obj[k] for k in ("fx", "fy", "cx", "cy")], what), what)
        for key in ("K", "cam_K", "camera_matrix", "intrinsics"):
            if key in obj:
                return _from_obj(obj[key], what)
        raise InputError(f"{what}: JSON object needs fx, fy, cx, cy or a 'K' / 'cam_K' entry")
    if isinstance(obj, list):
        if obj and all(isinstance(r, list) for r in obj):
            if len(obj) != 3 or any(len(r) != 3 for r in obj):
                raise InputError(f"{what}: a 3x3 matrix needs three rows of three numbers")
            return _from_numbers(_numbers([v for r in obj for v in r], what), what)
        return _from_numbers(_numbers(obj, what), what)
    raise InputError(f"{what}: cannot read intrinsics from {type(obj).__name__}")


def parse_K(value: Any, base_dir: str | Path | None = None, what: str = "K") -> np.ndarray:
    """Intrinsics ``(3, 3)`` float64 from any accepted form.

    Accepted: a path to a JSON file holding ``{"fx","fy","cx","cy"}`` (extra
    keys ignored), ``{"K": 3x3}``, ``{"cam_K": [9]}`` (BOP) or a bare 3x3 / 9 /
    4 list; an inline ``"fx,fy,cx,cy"`` string; or the same objects already
    parsed (from a pairs file). Relative paths are resolved against ``base_dir``.

    Raises:
        InputError: unreadable file, malformed content, NaN, non-positive focal.
    """
    if isinstance(value, np.ndarray):
        return validate_K(value, what)
    if isinstance(value, (str, Path)):
        text = str(value).strip()
        if not text:
            raise InputError(f"{what}: empty value")
        parts = text.split(",")
        if len(parts) in (4, 9):  # inline numbers win over a file of that odd name
            try:
                nums = [float(p) for p in parts]
            except ValueError:
                nums = None
            if nums is not None:
                if not all(math.isfinite(n) for n in nums):
                    raise InputError(f"{what}: contains NaN or infinite values")
                return validate_K(_from_numbers(nums, what), what)
        path = Path(text)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        if not readable_file(path):
            raise InputError(f"{what}: file not found: {path} (or give inline 'fx,fy,cx,cy')")
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{what}: cannot parse {path} as JSON: {exc}") from None
        return validate_K(_from_obj(obj, f"{what} ({path})"), f"{what} ({path})")
    return validate_K(_from_obj(value, what), what)
