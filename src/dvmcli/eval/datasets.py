"""Evaluation sets as (pairs, ground truth) rows in the CONTRACT's pairs format.

- A pairs file plus a gt.jsonl (``dvm synth`` output, ../shared/validation).
- A BOP scene folder: ``scene_gt.json``, ``scene_camera.json``,
  ``scene_gt_info.json``, ``rgb/`` (or ``gray/``); optional ``models_info.json``
  (beside the scene or one level up) for symmetries.
- A multi-view set with known cameras: ``cameras.jsonl`` lines
  ``{"image", "R" (world -> camera, OpenCV), "K", "prompt"?}`` of one static object.
Pairs are drawn with a seed, so the same call gives the same pairs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dvmcli.errors import InputError

__all__ = ["bop_pairs", "load_gt", "multiview_pairs"]


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"not found: {path}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None


def load_gt(path: str | Path) -> list[dict]:
    """Rows of a gt.jsonl (each needs ``id`` and a 3x3 ``R_delta``)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"ground-truth file not found: {p}")
    rows = []
    for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            g = json.loads(line)
            R = np.asarray(g["R_delta"], float)
            if R.shape != (3, 3) or "id" not in g:
                raise ValueError
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise InputError(f"{p}:{i}: expected {{'id', 'R_delta': 3x3, ...}}") from None
        rows.append(g)
    return rows


def _symmetries(info: dict, n_continuous: int = 36) -> list[list[list[float]]] | None:
    """BOP ``models_info`` symmetries as rotation matrices (continuous ones sampled)."""
    from scipy.spatial.transform import Rotation

    mats = [np.eye(3)]
    for s in info.get("symmetries_discrete", []):
        mats.append(np.asarray(s, float).reshape(4, 4)[:3, :3])
    for s in info.get("symmetries_continuous", []):
        axis = np.asarray(s["axis"], float)
        axis /= np.linalg.norm(axis)
        mats += [
            Rotation.from_rotvec(axis * a).as_matrix()
            for a in np.linspace(0, 2 * np.pi, n_continuous, endpoint=False)[1:]
        ]
    return [m.tolist() for m in mats] if len(mats) > 1 else None


def bop_pairs(
    scene: str | Path, n_pairs: int = 100, seed: int = 0, min_visib: float = 0.5
) -> tuple[list, list]:
    """Pairs of views of the same object in one BOP scene, with ground truth.

    Each pair: reference and query images with their ``bbox_obj`` boxes, K,
    the reference rotation and depth (BOP units, mm). Only instances with
    ``visib_fract >= min_visib`` and objects appearing once per image are used.
    """
    scene = Path(scene)
    gt = _read_json(scene / "scene_gt.json")
    cam = _read_json(scene / "scene_camera.json")
    info = _read_json(scene / "scene_gt_info.json")
    models = {}
    for cand in (
        scene / "models_info.json",
        scene.parent / "models_info.json",
        scene.parent.parent / "models" / "models_info.json",
    ):
        if cand.is_file():
            models = _read_json(cand)
            break
    img_dir = next((scene / d for d in ("rgb", "gray", "images") if (scene / d).is_dir()), None)
    if img_dir is None:
        raise InputError(f"{scene}: no rgb/ or gray/ image folder")
    by_obj: dict[int, list[dict]] = {}
    for im_id, anns in gt.items():
        ids = [a["obj_id"] for a in anns]
        files = sorted(img_dir.glob(f"{int(im_id):06d}.*"))
        if not files:
            continue
        for k, a in enumerate(anns):
            inf = info.get(im_id, [{}] * len(anns))[k]
            if ids.count(a["obj_id"]) != 1 or inf.get("visib_fract", 1.0) < min_visib:
                continue
            x, y, w, h = inf.get("bbox_obj", inf.get("bbox_visib", [0, 0, 0, 0]))
            if w <= 0 or h <= 0:
                continue
            by_obj.setdefault(int(a["obj_id"]), []).append(
                {
                    "image": str(files[0]),
                    "R": np.asarray(a["cam_R_m2c"], float).reshape(3, 3),
                    "t": np.asarray(a["cam_t_m2c"], float),
                    "K": np.asarray(cam[im_id]["cam_K"], float).reshape(3, 3),
                    "bbox": [float(x), float(y), float(x + w), float(y + h)],
                    "im": int(im_id),
                }
            )
    rng = np.random.default_rng(seed)
    objs = sorted(o for o, v in by_obj.items() if len(v) >= 2)
    if not objs:
        raise InputError(f"{scene}: no object is visible in two images")
    pairs, gts = [], []
    for k in range(n_pairs):
        o = objs[k % len(objs)]
        a, b = (by_obj[o][int(i)] for i in rng.choice(len(by_obj[o]), 2, replace=False))
        pid = f"{scene.name}-obj{o:02d}-{a['im']:06d}-{b['im']:06d}-{k}"
        pairs.append(
            {
                "id": pid,
                "ref": a["image"],
                "query": b["image"],
                "K": b["K"].tolist(),
                "K_ref": a["K"].tolist(),
                "bbox": b["bbox"],
                "ref_bbox": a["bbox"],
                "ref_rotation": a["R"].tolist(),
                "ref_depth": float(a["t"][2]),
            }
        )
        g = {
            "id": pid,
            "R_delta": (b["R"] @ a["R"].T).tolist(),
            "t_query": b["t"].tolist(),
            "bbox": b["bbox"],
            "object": f"obj{o:02d}",
            "R_ref": a["R"].tolist(),
            "R_query": b["R"].tolist(),
        }
        syms = _symmetries(models.get(str(o), {}))
        if syms:
            g["symmetries"] = syms
        gts.append(g)
    return pairs, gts


def multiview_pairs(folder: str | Path, n_pairs: int = 100, seed: int = 0) -> tuple[list, list]:
    """Random pairs from ``cameras.jsonl`` (one static object, cameras known)."""
    folder = Path(folder)
    path = folder / "cameras.jsonl"
    if not path.is_file():
        raise InputError(f"{folder}: no cameras.jsonl")
    cams = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    if len(cams) < 2:
        raise InputError(f"{path}: needs at least two cameras")
    rng = np.random.default_rng(seed)
    pairs, gts = [], []
    for k in range(n_pairs):
        i, j = (int(v) for v in rng.choice(len(cams), 2, replace=False))
        a, b = cams[i], cams[j]
        Ra, Rb = np.asarray(a["R"], float), np.asarray(b["R"], float)
        pid = f"{folder.name}-{k:04d}"
        row = {
            "id": pid,
            "ref": str(folder / a["image"]),
            "query": str(folder / b["image"]),
            "K": b["K"],
            "K_ref": a["K"],
        }
        if a.get("prompt"):
            row["prompt"] = a["prompt"]
        pairs.append(row)
        gts.append({"id": pid, "R_delta": (Rb @ Ra.T).tolist(), "object": folder.name})
    return pairs, gts
