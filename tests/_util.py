"""Small helpers shared by several test files (imported as ``from _util import ...``)."""

from __future__ import annotations

from dataclasses import dataclass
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


@dataclass
class MissionResult:
    """Just the WindowResult fields the controller and the mission read."""

    t1_us: int
    pose_valid: bool = True
    stable: bool = True
    state: np.ndarray | None = None
    track_state: str = "tracking"
    T_cam_body: np.ndarray | None = None


def mission_result(t_us, p=(0.0, 0.0, 1.5), yaw=0.0, valid=True, stable=True, track="tracking") -> MissionResult:
    """A window result at camera-frame position ``p`` (m) and yaw (rad); no state when not ``valid``."""
    s = np.zeros(12)
    s[:3] = p
    s[5] = yaw
    return MissionResult(t_us, valid, stable, s if valid else None, track)
