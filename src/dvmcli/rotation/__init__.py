"""Relative rotation between two object crops: a registry of backends.

A backend is called as ``backend(ref_crop, query_crop, K_ref, K_query)`` with
``(S, S, 3)`` uint8 RGB crops and the ``(3, 3)`` intrinsics of those crops, and
returns a :class:`RotationEstimate` whose ``delta_R`` maps reference-camera
coordinates to query-camera coordinates (``R_q = delta_R @ R_r``). Add a
backend by decorating a factory with ``@ROTATIONS.register("name")``.
"""

from __future__ import annotations

from dvmcli.errors import InputError
from dvmcli.rotation.base import ROTATIONS, RotationBackend, RotationEstimate, crop_size

__all__ = [
    "ROTATIONS", "RotationBackend", "RotationEstimate", "crop_size", "get_rotation_backend", "load_model",
    "register_builtin_backends",
]  # fmt: skip


def get_rotation_backend(
    name: str,
    *,
    weights: str | None = None,
    features: str | None = None,
    fallback: str | None = None,
    precision: str | None = None,
    **kwargs,
) -> RotationBackend:
    """Instantiate the rotation backend ``name`` (ValueError lists the valid names).

    Raises:
        InputError: ``weights``, ``features``, ``fallback`` or ``precision`` given to a
            backend that does not use it (never silently ignored).
    """
    # Importing here registers the built-in backends without import-time cost
    # for users of the registry alone.
    register_builtin_backends()
    factory = ROTATIONS.get(name)
    accepts = getattr(factory, "accepts", frozenset())
    given = (("weights", weights), ("features", features), ("fallback", fallback), ("precision", precision))
    opts = {k: v for k, v in given if v is not None}
    for option in opts:
        if option not in accepts:
            users = ", ".join(
                n for n in ROTATIONS.names() if option in getattr(ROTATIONS.get(n), "accepts", ())
            )
            raise InputError(
                f"--{option} does not apply to the {name!r} rotation backend (it is for: {users})"
            )
    return factory(**opts, **kwargs)


def register_builtin_backends() -> None:
    """Import the built-in backends so that they register themselves."""
    from dvmcli.rotation import dvmnet, fused, matching  # noqa: F401


def load_model(path_or_name, config=None, device: str = "cpu"):
    """A DVMNet from a weights path or bundled name (see :func:`dvmcli.rotation.checkpoint.load_model`).

    The model takes ``(ref, query)`` as ``(B, 3, H, W)`` ImageNet-normalised tensors
    and returns ``out["rotation"]`` ``(B, 3, 3)`` (reference camera -> query camera),
    with ``out["voxel_weight"]`` ``(B, L)`` and the reconstructed masks.
    """
    from dvmcli.rotation.checkpoint import load_model as _load

    return _load(path_or_name, config=config, device=device)
