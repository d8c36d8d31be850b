"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL_DIR = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture
def real_dir() -> Path:
    """The real recordings folder (../shared/data/real); skips when absent."""
    if not REAL_DIR.is_dir():
        pytest.skip(f"real recordings not found at {REAL_DIR} (they live outside the project)")
    return REAL_DIR


@pytest.fixture(scope="session")
def ros2_store():
    """rosbags' ROS 2 typestore with the event camera messages registered (``_util.ros2_typestore``)."""
    from _util import ros2_typestore

    return ros2_typestore()


try:  # no example database in the work tree; runs stay reproducible from their seeds
    import tempfile

    from hypothesis import settings as _hyp_settings
    from hypothesis.configuration import set_hypothesis_home_dir

    set_hypothesis_home_dir(str(Path(tempfile.gettempdir()) / "evperiscope-tests-hypothesis"))  # not the work tree

    _hyp_settings.register_profile("evperiscope", database=None, derandomize=True)
    _hyp_settings.load_profile("evperiscope")
except ImportError:  # hypothesis is a dev dependency
    pass
