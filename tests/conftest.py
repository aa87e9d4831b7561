from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
EXAMPLES = ROOT / "examples"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def shared_or_skip(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent (the shared folder sits beside the clone in CI)")
    return p


try:
    from hypothesis import settings

    # Timing on this shared 2-core machine is too noisy for per-example deadlines.
    settings.register_profile("dvm", deadline=None, max_examples=100)
    settings.load_profile("dvm")
except ImportError:  # pragma: no cover - hypothesis is a test extra
    pass
