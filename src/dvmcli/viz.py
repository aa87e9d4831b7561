"""Overlays: the query with its box and the object's axes, the reference beside it.

The axes drawn on the query are the columns of ``R_q = delta_R @ R_r`` (the
reference axes are the identity when no ``R_r`` is given), anchored at the
object centre and projected through the query K. x is red, y green, z blue.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dvmcli.io.results import atomic_write_bytes

__all__ = ["draw_axes", "draw_overlay", "render_result", "save_png"]

PANEL_HEIGHT = 480  # both panels are drawn at this height, whatever the input size
AXIS_COLOURS = ((230, 40, 40), (40, 200, 40), (50, 90, 255))  # RGB for x, y, z
BOX_COLOUR = (255, 210, 0)
FAINT = (230, 230, 230)  # other proposals (viz --proposals)


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray | None:
    z = X[..., 2]
    if np.any(z <= 1e-6):
        return None
    p = (K @ X.T).T
    return p[:, :2] / p[:, 2:3]


def draw_axes(img: np.ndarray, K: np.ndarray, R: np.ndarray, center: np.ndarray,
              length: float, thickness: int) -> None:  # fmt: skip
    """Draw the columns of ``R`` ``(3,3)`` as arrows from ``center`` ``(3,)`` (camera
    frame, any unit) of 3D length ``length``; ``K`` is for ``img``'s pixels. In place."""
    ends = center[None] + length * R.T  # row i: centre + length * (i-th axis)
    pts = _project(K, np.vstack([center[None], ends]))
    if pts is None or not np.all(np.isfinite(pts)):
        return
    o = pts[0] - 0.5  # corner-origin pixels -> OpenCV's centre-origin drawing
    order = np.argsort(-ends[:, 2])  # far axes first, so near ones are drawn on top
    for i in order:
        e = pts[1 + i] - 0.5
        cv2.arrowedLine(img, _pt(o), _pt(e), AXIS_COLOURS[i], thickness, cv2.LINE_AA, tipLength=0.12)


def _pt(p) -> tuple[int, int]:
    lim = 1 << 15  # OpenCV drawing needs coordinates that fit its int range
    return int(np.clip(round(p[0]), -lim, lim)), int(np.clip(round(p[1]), -lim, lim))


def _panel(img: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    s = PANEL_HEIGHT / img.shape[0]
    w = max(1, round(img.shape[1] * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.resize(img, (w, PANEL_HEIGHT), interpolation=interp)
    sx, sy = w / img.shape[1], PANEL_HEIGHT / img.shape[0]
    Ks = np.diag([sx, sy, 1.0]) @ K
    return np.ascontiguousarray(out), Ks, s


def _text(img, text, org, scale, colour=(255, 255, 255)) -> None:
    """Text on a darkened band, legible on any background."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    x0, y0, x1, y1 = (
        max(x - 3, 0),
        max(y - h - 4, 0),
        min(x + w + 3, img.shape[1]),
        min(y + base + 2, img.shape[0]),
    )
    img[y0:y1, x0:x1] = (img[y0:y1, x0:x1] * 0.35).astype(np.uint8)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _object_axes(panel, K, R, box, thickness) -> None:
    x0, y0, x1, y1 = box
    center_px = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), 1.0])
    ray = np.linalg.solve(K, center_px)  # z = 1
    # Axes about half the box, at unit depth (the drawing is scale-free); capped so a
    # whole-image box does not draw them off the panel.
    side_px = min(0.45 * max(x1 - x0, y1 - y0), 0.3 * min(panel.shape[:2]))
    length = side_px / K[0, 0]
    draw_axes(panel, K, R, ray, length, thickness)


def draw_overlay(
    query: np.ndarray, ref: np.ndarray, result: dict,
    K: np.ndarray | None = None, K_ref: np.ndarray | None = None, proposals: bool = False,
) -> np.ndarray:  # fmt: skip
    """Side-by-side PNG-ready ``(PANEL_HEIGHT, W, 3)`` uint8 RGB: query with box and
    axes of ``R_q``, reference with its box and axes of ``R_r``, and a legend.

    ``proposals``: also draw the detector's other proposals (``bbox.proposals``)
    faintly, with their scores, under the winner's bold box."""
    K = np.asarray(result.get("K") if K is None else K, dtype=np.float64)
    K_ref = np.asarray(result.get("K_ref") if K_ref is None else K_ref, dtype=np.float64)
    dR = np.asarray(result["rotation"]["matrix"], dtype=np.float64)
    R_r = result.get("ref_rotation")
    R_r = np.eye(3) if R_r is None else np.asarray(R_r, dtype=np.float64)
    qp, Kq, sq = _panel(query, K)
    rp, Kr, sr = _panel(ref, K_ref)
    th = 3
    if proposals:
        faint = qp.copy()
        for prop in result["bbox"].get("proposals", [])[1:]:
            b = [v * sq for v in prop["xyxy"]]
            cv2.rectangle(faint, _pt((b[0], b[1])), _pt((b[2] - 1, b[3] - 1)), FAINT, 1, cv2.LINE_AA)
            _text(faint, f"{prop['score']:.2f}", _pt((b[0] + 2, b[1] + 12)), 0.4, FAINT)
        qp[:] = cv2.addWeighted(faint, 0.6, qp, 0.4, 0)
    for panel, Kp, s, box, R in ((qp, Kq, sq, result["bbox"]["xyxy"], dR @ R_r),
                                 (rp, Kr, sr, result["ref_bbox"]["xyxy"], R_r)):  # fmt: skip
        b = [v * s for v in box]
        cv2.rectangle(panel, _pt((b[0], b[1])), _pt((b[2] - 1, b[3] - 1)), BOX_COLOUR, 2, cv2.LINE_AA)
        _object_axes(panel, Kp, R, b, th)
    gap = np.full((PANEL_HEIGHT, 8, 3), 40, np.uint8)
    canvas = np.ascontiguousarray(np.hstack([qp, gap, rp]))
    fs = 0.55
    _text(canvas, "query", (10, 24), fs)
    _text(canvas, "reference", (qp.shape[1] + 18, 24), fs)
    rot = result["rotation"]
    lines = [
        f"dR {rot['angle_deg']:.1f} deg  conf {result.get('confidence', 0):.2f}",
        f"box: {result['bbox']['source']}  rot: {result.get('model', {}).get('rotation', '?')}",
    ]
    y = PANEL_HEIGHT - 16 - 24 * (len(lines) - 1)
    for line in lines:
        _text(canvas, line, (10, y), fs)
        y += 24
    x = max(10, canvas.shape[1] - 140)
    for i, name in enumerate("xyz"):
        cv2.line(canvas, (x + 44 * i, 44), (x + 44 * i + 16, 44), AXIS_COLOURS[i], 4, cv2.LINE_AA)
        _text(canvas, name, (x + 44 * i + 22, 50), fs, AXIS_COLOURS[i])
    return canvas


def save_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB image as PNG atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, buf.tobytes())


def render_result(result: dict, base_dir: Path | None = None, proposals: bool = False) -> np.ndarray:
    """Load a result's images (paths relative to ``base_dir`` if not found as
    given) and draw its overlay (``proposals``: see :func:`draw_overlay`)."""
    from dvmcli.errors import InputError
    from dvmcli.io.images import load_image

    def find(p: str) -> Path:
        path = Path(p)
        if not path.exists() and base_dir is not None and not path.is_absolute():
            path = base_dir / path
        return path

    if result.get("error"):
        raise InputError(f"result {result.get('id')!r} is an error record: {result['error']}")
    for key in ("rotation", "bbox", "ref_bbox", "K", "K_ref"):
        if key not in result:
            raise InputError(f"result {result.get('id')!r} lacks '{key}'; cannot draw it")
    query, ref = load_image(find(result["query"])), load_image(find(result["ref"]))
    return draw_overlay(query, ref, result, proposals=proposals)
