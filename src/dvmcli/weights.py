"""The one weights resolver: an explicit path first, then a bundled name.

Files are read safely: safetensors, or ``torch.load(weights_only=True,
map_location="cpu")`` for ``.pt`` / ``.pth`` / ``.ckpt`` (a pickle that would
run code is refused). Every load reports the file's sha256.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from dvmcli.errors import WeightsError

__all__ = ["ResolvedWeights", "bundled_weights", "load_state_dict", "resolve_weights", "safetensors_metadata",
           "state_part", "weights_dirs", "with_prefix"]  # fmt: skip

SUFFIXES = (".safetensors", ".pt", ".pth", ".ckpt", ".bin")


@dataclass(frozen=True)
class ResolvedWeights:
    name: str  # bundled name, or the file name for an explicit path
    path: Path  # the file
    sha256: str  # hex digest of the file's bytes


def weights_dirs() -> list[Path]:
    """Where bundled names are looked up: ``$DVM_WEIGHTS_DIR``, then the
    project's ``weights/`` folder beside ``src/`` (editable installs)."""
    dirs = []
    if os.environ.get("DVM_WEIGHTS_DIR"):
        dirs.append(Path(os.environ["DVM_WEIGHTS_DIR"]))
    dirs.append(Path(__file__).resolve().parents[2] / "weights")
    return [d for d in dirs if d.is_dir()]


def bundled_weights() -> dict[str, Path]:
    """Bundled name -> file, e.g. ``{"dvmnet-lite": .../weights/dvmnet-lite.safetensors}``."""
    out: dict[str, Path] = {}
    for d in reversed(weights_dirs()):  # earlier dirs win
        for f in sorted(d.iterdir()):
            if f.suffix in SUFFIXES:
                out[f.stem] = f
    return out


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_weights(name_or_path: str | os.PathLike) -> ResolvedWeights:
    """An existing file path, else a bundled name; WeightsError lists the known names."""
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return ResolvedWeights(p.name, p, sha256_file(p))
    bundled = bundled_weights()
    if str(name_or_path) in bundled:
        f = bundled[str(name_or_path)]
        return ResolvedWeights(str(name_or_path), f, sha256_file(f))
    if p.suffix in SUFFIXES or os.sep in str(name_or_path):
        raise WeightsError(f"weights file not found: {p}")
    known = ", ".join(sorted(bundled)) or "none"
    raise WeightsError(f"unknown weights {str(name_or_path)!r}: not a file, and not a bundled name ({known})")


def load_state_dict(path: str | os.PathLike, entry: str | None = None) -> dict[str, torch.Tensor]:
    """Tensors from a weights file, on the CPU, never running code from it.

    Lightning checkpoints (``{"state_dict": ...}``) are unwrapped, as is the
    nested dict under ``entry`` when one is named (e.g. DISK's ``"extractor"``);
    other non-tensor entries are dropped.
    """
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"weights file not found: {p}")
    if p.stat().st_size == 0:
        raise WeightsError(f"weights file is empty: {p}")
    if p.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(p), device="cpu")
        except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
            raise WeightsError(f"corrupt safetensors file {p}: {exc}") from None
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # the unpickler raises many types; all mean "refused"
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "weights_only" in str(exc) or "Unsupported global" in str(exc):
            raise WeightsError(
                f"refusing {p}: it holds Python objects that would run code when loaded "
                f"(only tensors are accepted; convert it to safetensors)"
            ) from None
        raise WeightsError(f"cannot read weights {p}: {msg}") from None
    if entry is not None:
        if not (isinstance(obj, dict) and isinstance(obj.get(entry), dict)):
            raise WeightsError(f"{p}: no state dict under {entry!r}")
        obj = obj[entry]
    elif isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise WeightsError(f"{p}: expected a state dict, got {type(obj).__name__}")
    return {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def safetensors_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The string metadata of a .safetensors file (``{}`` for another kind of file or none)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return {}
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def state_part(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The entries of ``state`` whose keys start with ``prefix`` (``"refine."``), the prefix
    removed: one part of a file that holds several."""
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def with_prefix(part: torch.nn.Module | dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The inverse of :func:`state_part`: a module's state dict (or a dict of tensors) with
    ``prefix`` put before each key, detached and contiguous, as safetensors writes them."""
    state = part.state_dict() if isinstance(part, torch.nn.Module) else part
    return {prefix + k: v.detach().contiguous() for k, v in state.items()}
