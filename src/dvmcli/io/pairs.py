"""The pairs file (JSONL, one pair per line; CONTRACT.md 'Pairs file')."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvmcli.errors import InputError
from dvmcli.io.intrinsics import parse_K
from dvmcli.io.paths import is_file, readable_file

__all__ = ["PairSpec", "parse_box", "parse_pair", "parse_rotation", "read_pairs"]


@dataclass(frozen=True)
class PairSpec:
    """One pair to estimate, with paths already resolved."""

    id: str  # unique id of the pair (line number when the file gives none)
    ref: Path  # reference image
    query: Path  # query image
    prompt: str | None = None  # text naming the object, for text-prompted detectors
    K: np.ndarray | None = None  # (3,3) query intrinsics, pixels; None: default
    K_ref: np.ndarray | None = None  # (3,3) reference intrinsics; None: same as K
    bbox: tuple[float, float, float, float] | None = None  # query box xyxy px; None: detect
    ref_bbox: tuple[float, float, float, float] | None = None  # reference box; None: crop
    ref_rotation: np.ndarray | None = None  # (3,3) R_r, object to reference camera
    ref_depth: float | None = None  # reference object depth, any unit (metres)


def parse_box(value: Any, what: str = "bbox") -> tuple[float, float, float, float]:
    """A box ``x0,y0,x1,y1`` (string or 4 numbers) in pixels; must have positive area."""
    if isinstance(value, str):
        parts = [p for p in value.replace(" ", ",").split(",") if p]
        try:
            nums = [float(p) for p in parts]
        except ValueError:
            raise InputError(f"{what}: expected 'x0,y0,x1,y1' numbers, got {value!r}") from None
    elif isinstance(value, (list, tuple)):
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise InputError(f"{what}: expected 4 numbers, got {value!r}")
        nums = [float(v) for v in value]
    else:
        raise InputError(f"{what}: expected 'x0,y0,x1,y1', got {value!r}")
    if len(nums) != 4:
        raise InputError(f"{what}: expected 4 numbers x0,y0,x1,y1, got {len(nums)}")
    if not all(math.isfinite(v) for v in nums):
        raise InputError(f"{what}: contains NaN or infinite values")
    x0, y0, x1, y1 = nums
    if x1 <= x0 or y1 <= y0:
        raise InputError(f"{what}: empty or inverted box {nums} (need x1 > x0 and y1 > y0)")
    return x0, y0, x1, y1


def parse_rotation(value: Any, base_dir: Path | None = None, what: str = "ref_rotation") -> np.ndarray:
    """A rotation matrix ``(3, 3)`` from a 3x3 list, 9 numbers, or a JSON file holding
    either (optionally under ``"R"``, ``"matrix"`` or BOP's ``"cam_R_m2c"``)."""
    obj = value
    if isinstance(value, (str, Path)):
        path = Path(value)
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        if not readable_file(path):
            raise InputError(f"{what}: file not found: {path}")
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{what}: cannot parse {path} as JSON: {exc}") from None
    if isinstance(obj, dict):
        for key in ("R", "matrix", "rotation", "cam_R_m2c"):
            if key in obj:
                obj = obj[key]
                break
        else:
            raise InputError(f"{what}: JSON object needs an 'R' or 'matrix' entry")
    try:
        R = np.asarray(obj, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a 3x3 rotation matrix") from None
    if not np.all(np.isfinite(R)):
        raise InputError(f"{what}: contains NaN or infinite values")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise InputError(f"{what}: not a rotation matrix (needs R R^T = I, det R = +1)")
    return R


def parse_pair(obj: Any, base: Path, lineno: int = 0) -> PairSpec:
    """One pairs-file object to a :class:`PairSpec`; paths relative to ``base``."""
    if not isinstance(obj, dict):
        raise InputError("expected a JSON object")
    for key in ("ref", "query"):
        if not isinstance(obj.get(key), str) or not obj[key].strip():
            raise InputError(f"'{key}' (an image path) is required")
    pid = obj.get("id", f"line-{lineno}")
    if not isinstance(pid, (str, int)) or isinstance(pid, bool):
        raise InputError("'id' must be a string")

    def path(key: str) -> Path:
        p = Path(obj[key])
        return p if p.is_absolute() else base / p

    prompt = obj.get("prompt")
    if prompt is not None and not isinstance(prompt, str):
        raise InputError("'prompt' must be a string")
    depth = obj.get("ref_depth")
    if depth is not None:
        if isinstance(depth, bool) or not isinstance(depth, (int, float)) or not depth > 0:
            raise InputError(f"'ref_depth' must be a positive number, got {depth!r}")
        if not math.isfinite(depth):
            raise InputError("'ref_depth' must be finite")
    return PairSpec(
        id=str(pid),
        ref=path("ref"),
        query=path("query"),
        prompt=prompt.strip() if isinstance(prompt, str) and prompt.strip() else None,
        K=parse_K(obj["K"], base, "K") if obj.get("K") is not None else None,
        K_ref=parse_K(obj["K_ref"], base, "K_ref") if obj.get("K_ref") is not None else None,
        bbox=parse_box(obj["bbox"]) if obj.get("bbox") is not None else None,
        ref_bbox=parse_box(obj["ref_bbox"], "ref_bbox") if obj.get("ref_bbox") is not None else None,
        ref_rotation=(
            parse_rotation(obj["ref_rotation"], base) if obj.get("ref_rotation") is not None else None
        ),
        ref_depth=float(depth) if depth is not None else None,
    )


def read_pairs(path: str | Path) -> Iterator[tuple[int, PairSpec | InputError, str | None]]:
    """Yield ``(line_number, spec_or_error, raw_id)`` for every non-blank line.

    A broken line yields an :class:`InputError` instead of a spec (so a batch
    can write an error record and go on); ``raw_id`` is the line's ``id`` when
    it could be read. Relative paths are resolved against the file's folder.

    Raises:
        InputError: the file itself is missing or unreadable.
    """
    p = Path(path)
    if not is_file(p):
        raise InputError(f"pairs file not found: {p}")
    base = p.resolve().parent
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read pairs file {p}: {exc}") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        raw_id = None
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            yield lineno, InputError(f"{p.name}:{lineno}: not valid JSON ({exc.msg})"), None
            continue
        if isinstance(obj, dict) and isinstance(obj.get("id"), (str, int)):
            raw_id = str(obj["id"])
        try:
            yield lineno, parse_pair(obj, base, lineno), raw_id
        except InputError as exc:
            yield lineno, InputError(f"{p.name}:{lineno}: {exc}"), raw_id
