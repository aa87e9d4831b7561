"""Exceptions that reach the user as one line ("error: ...") with exit code 2."""

from __future__ import annotations


class DvmError(Exception):
    """Base class of every error dvm reports without a traceback."""


class InputError(DvmError, ValueError):
    """A file, value or option given by the user is missing or invalid."""


class WeightsError(DvmError):
    """Weights are missing, corrupt, unsafe or do not fit the model."""
