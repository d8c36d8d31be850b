"""Small helpers shared by several test files (imported as ``from _util import ...``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evperiscope.events import EVENT_DTYPE

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def real_path(rel: str) -> Path:
    """A file of the real recordings folder (../shared/data/real); skips the test when it is absent."""
    p = REAL / rel
    if not p.exists():
        pytest.skip(f"real recording not found: {p} (they live outside the project)")
    return p


def random_events(n: int, seed: int, width: int = 640, height: int = 480,
                  t0: int = 1_700_000_000_000_000, span_us: int = 500_000) -> np.ndarray:
    """``n`` seeded uniform events in EVENT_DTYPE, time-sorted over ``[t0, t0 + span_us)``."""
    rng = np.random.default_rng(seed)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["t"] = t0 + np.sort(rng.integers(0, span_us, n))
    ev["p"] = rng.integers(0, 2, n)
    return ev
