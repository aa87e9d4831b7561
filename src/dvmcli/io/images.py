"""Image loading: any PIL format to an RGB uint8 array, EXIF orientation applied."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from dvmcli.errors import InputError
from dvmcli.io.paths import exists, is_dir

__all__ = ["MIN_SIDE", "decode_image", "load_image", "to_rgb8"]

MIN_SIDE = 8  # pixels; smaller images cannot hold a detectable object
MAX_PIXELS = 200_000_000  # refuse decompression bombs beyond this


def to_rgb8(img: Image.Image) -> np.ndarray:
    """A PIL image in any mode to ``(H, W, 3)`` uint8 RGB.

    16-bit and float images are scaled by their own range (``I;16`` by 1/257);
    transparency is composited over black, the background DVMNet's masked
    training images have.
    """
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N"):
        a = np.asarray(img, dtype=np.uint16).astype(np.float32) / 257.0
        return np.repeat(np.clip(a + 0.5, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    if img.mode in ("I", "F"):
        a = np.asarray(img, dtype=np.float64)
        a = np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0)
        peak = a.max(initial=0)
        # 32-bit integer images are usually 16-bit data (PNG I mode); floats use their range.
        hi = (255.0 if peak <= 255 else 65535.0) if img.mode == "I" else max(peak, 1.0)
        a = np.clip(a / hi * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(a[..., None], 3, axis=2)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        black = Image.new("RGBA", rgba.size, (0, 0, 0, 255))
        return np.asarray(Image.alpha_composite(black, rgba).convert("RGB"))
    return np.asarray(img.convert("RGB"))


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB, upright per its EXIF orientation.

    Accepts whatever PIL decodes (PNG, JPEG incl. CMYK, BMP, TIFF, WebP, ...),
    judged by content, not by the file extension.

    Raises:
        InputError: missing, empty, truncated or undecodable file, or an image
            smaller than ``MIN_SIDE`` pixels on a side.
    """
    p = Path(path)
    if not exists(p):
        raise InputError(f"image not found: {p}")
    if is_dir(p):
        raise InputError(f"image path is a folder, not a file: {p}")
    if p.stat().st_size == 0:
        raise InputError(f"image file is empty: {p}")
    return _decode(p, str(p))


def decode_image(data: bytes, name: str = "image") -> np.ndarray:
    """Encoded image bytes (any format PIL reads) as ``(H, W, 3)`` uint8 RGB, as
    :func:`load_image` reads a file; ``name`` names the input in errors.

    Raises:
        InputError: empty, truncated or undecodable data, or an image smaller than
            ``MIN_SIDE`` pixels on a side.
    """
    if not data:
        raise InputError(f"{name} is empty")
    return _decode(io.BytesIO(data), name)


def _decode(source, name: str) -> np.ndarray:
    try:
        with Image.open(source) as img:
            if img.width * img.height > MAX_PIXELS:
                raise InputError(f"image too large ({img.width}x{img.height}): {name}")
            img.load()
            img = ImageOps.exif_transpose(img)
            arr = to_rgb8(img)
    except InputError:
        raise
    except UnidentifiedImageError:
        raise InputError(f"not a readable image (unknown format): {name}") from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"cannot decode image {name}: {exc}") from None
    h, w = arr.shape[:2]
    if min(h, w) < MIN_SIDE:
        raise InputError(f"image is {w}x{h} pixels, smaller than {MIN_SIDE} on a side: {name}")
    return np.array(arr, dtype=np.uint8, order="C")  # a writable copy
