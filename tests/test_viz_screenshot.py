"""Headless Chromium screenshots of the Rerun web viewer and the viser panel, both from 127.0.0.1.

Skips with a reason when Debian's `chromium` is not installed (apt-get install chromium).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evperiscope.camera import default_camera
from evperiscope.config import Config
from evperiscope.observe import RunInfo
from evperiscope.viz.screenshot import find_chromium, screenshot
from evperiscope.viz.synthetic import synthetic_frames

pytestmark = pytest.mark.skipif(find_chromium() is None,
                                reason="chromium not installed (Debian: apt-get install chromium)")


def inferno_hot_pixels(png: bytes, y0: int = 0, x1: int | None = None) -> int:
    """Pixels of the bright end of the decay colormap (yellow / orange: high R, mid G, low B),
    below row ``y0`` and left of column ``x1`` (away from orange warning badges of the UIs)."""
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[y0:, :x1]
    b, g, r = img[..., 0].astype(int), img[..., 1].astype(int), img[..., 2].astype(int)
    return int(np.count_nonzero((r > 200) & (g > 90) & (g < 230) & (b < 110)))


def test_tuning_panel_screenshot(tmp_path):
    from evperiscope.runtime import RunControl
    from evperiscope.viz.tuning_panel import TuningPanel

    cam = default_camera()
    panel = TuningPanel(Config(), RunControl(paused=True), camera=cam, image_hz=1000)
    try:
        panel.on_start(RunInfo("screenshot", cam, Config()))
        for f in synthetic_frames(6, cam):
            panel.on_window(f)
        out = tmp_path / "panel.png"
        assert panel.url.startswith("http://127.0.0.1:")
        r = screenshot(panel.url, out, width=1200, height=800, wait_s=5, settle_s=0,
                       until=lambda png: inferno_hot_pixels(png, y0=200) > 200, until_timeout_s=40, poll_s=2)
        png = out.read_bytes()
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (800, 1200, 3)
        assert r["ready"], "the decay image never appeared in the panel"
        assert inferno_hot_pixels(png, y0=200) > 200  # the software-WebGL notice (orange) sits above
    finally:
        panel.stop()


def test_rerun_web_viewer_screenshot(tmp_path):
    from evperiscope.viz.rerun_bridge import RerunObserver
    from evperiscope.viz.server import RerunWebServer

    cam = default_camera()
    rrd = tmp_path / "shot.rrd"
    obs = RerunObserver(rrd, image_every=1, decay_colormap=True)  # inferno: what inferno_hot_pixels finds
    obs.on_start(RunInfo("screenshot", cam, Config(), has_ground_truth=True))
    for f in synthetic_frames(12, cam):
        obs.on_window(f)
    obs.close()
    with RerunWebServer([rrd]) as srv:
        assert srv.url.startswith("http://127.0.0.1:")
        out = tmp_path / "rerun.png"
        r = screenshot(srv.url, out, width=1400, height=900, wait_s=10, settle_s=0,
                       until=lambda png: inferno_hot_pixels(png, y0=60, x1=700) > 150, until_timeout_s=75,
                       poll_s=4)
    assert r["ready"], "the recording's decay image never appeared in the web viewer"
    img = cv2.imdecode(np.frombuffer(out.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (900, 1400, 3)
    # the decay view is in the top-left of the layout, below the top bar (whose orange
    # "software rasterizer" badge must not count)
    assert inferno_hot_pixels(out.read_bytes(), y0=60, x1=700) > 150
