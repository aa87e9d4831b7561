"""How large a crop the rotation stage makes for an object.

No torch here: the batch engine reads it to plan a run (which pairs may reach the
cascade's costly second stage) before any worker has loaded a model.
"""

from __future__ import annotations

import math

__all__ = ["DEFAULT_INPUT_SIZE", "DEFAULT_MAX_UPSAMPLE", "MIN_INPUT_SIZE", "working_size"]

DEFAULT_INPUT_SIZE = 512  # crop side, px, of the learned extractors (SIFT keeps its own 384)
# A crop is made at most this many times larger than the object's square in the image (then
# at least MIN_INPUT_SIZE): upsampling adds no detail, only pixels to run the networks on.
DEFAULT_MAX_UPSAMPLE: float | None = 4.0
MIN_INPUT_SIZE = 128


def working_size(side_px: float, input_size: int, max_upsample: float | None = DEFAULT_MAX_UPSAMPLE) -> int:
    """Crop side for an object square of ``side_px`` image pixels: ``input_size``, or less where
    that would upsample it more than ``max_upsample`` times (None: never less), as a multiple
    of 32 and at least :data:`MIN_INPUT_SIZE`."""
    if max_upsample is None:
        return int(input_size)
    want = math.ceil(float(side_px) * max_upsample / 32) * 32
    return int(min(input_size, max(MIN_INPUT_SIZE, want)))
