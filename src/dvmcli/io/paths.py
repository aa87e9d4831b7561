"""Path checks that never raise: a name that is too long or holds a NUL byte is just absent."""

from __future__ import annotations

from pathlib import Path

__all__ = ["exists", "is_dir", "is_file", "readable_file"]


def _check(path: Path, what: str) -> bool:
    try:
        return getattr(Path(path), what)()
    except (OSError, ValueError):
        return False


def is_file(path) -> bool:
    return _check(path, "is_file")


def is_dir(path) -> bool:
    return _check(path, "is_dir")


def exists(path) -> bool:
    return _check(path, "exists")


def readable_file(path) -> bool:
    """A file or a pipe (``<(...)`` in a shell): anything that exists and is not a folder."""
    return exists(path) and not is_dir(path)
