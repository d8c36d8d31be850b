"""Tuning panel: drive the viser GUI as a browser would (websocket, loopback), against a real pipeline run."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

viser = pytest.importorskip("viser")
msgspec = pytest.importorskip("msgspec")
zstandard = pytest.importorskip("zstandard")
from websockets.sync.client import connect  # noqa: E402

from viser._messages import GuiUpdateMessage, ViewerCameraMessage  # noqa: E402

from evperiscope.camera import default_camera  # noqa: E402
from evperiscope.config import Config, load_config  # noqa: E402
from evperiscope.events import iter_windows  # noqa: E402
from evperiscope.observe import Observer  # noqa: E402
from evperiscope.pipeline import Pipeline  # noqa: E402
from evperiscope.runtime import RunControl, Runner  # noqa: E402
from evperiscope.viz.synthetic import ArraySource, synthetic_events  # noqa: E402
from evperiscope.viz.tuning_panel import TuningPanel  # noqa: E402


class Browser:
    """A minimal viser client: the versioned subprotocol, a camera message first, then GUI updates."""

    def __init__(self, port: int) -> None:
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                          max_size=64 * 1024 * 1024, open_timeout=10)
        self.received: list[dict] = []
        self._lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self.send(ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -3.0), fov=1.0, near=0.01,
                                      far=100.0, image_height=800, image_width=1200, look_at=(0.0, 0.0, 0.0),
                                      up_direction=(0.0, -1.0, 0.0)))

    def send(self, msg) -> None:
        self.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def set_value(self, uuid: str, value) -> None:
        self.send(GuiUpdateMessage(uuid, {"value": value}))

    def _read(self) -> None:
        dctx = zstandard.ZstdDecompressor()
        while not self._stop:
            try:
                raw = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            inner = msgspec.msgpack.decode(dctx.decompress(raw[16:16 + n_comp], max_output_size=n_inner))
            with self._lock:
                self.received.extend(inner["messages"])

    def updates_for(self, uuid: str) -> list[dict]:
        with self._lock:
            return [m["updates"] for m in self.received if m.get("type") == "GuiUpdateMessage" and m["uuid"] == uuid]

    def close(self) -> None:
        self._stop = True
        self.ws.close()
        self._thread.join(5)


class Capture(Observer):
    def __init__(self) -> None:
        self.frames: list[tuple[int, np.ndarray]] = []
        self.configs: list[tuple[int, Config, dict]] = []
        self.logs: list[str] = []
        self.cond = threading.Condition()

    def on_window(self, frame) -> None:
        with self.cond:
            self.frames.append((frame.result.index, frame.result.decay.copy()))
            self.cond.notify_all()

    def on_config(self, t_us, config, changed) -> None:
        self.configs.append((t_us, config, changed))

    def on_log(self, t_us, level, text) -> None:
        self.logs.append(text)


def wait_for(pred, timeout_s: float = 10.0, what: str = "condition") -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def live_run():
    cam = default_camera()
    cfg = Config()
    ev, _ = synthetic_events(0.25, cam, seed=2)
    control = RunControl(paused=True)
    panel = TuningPanel(cfg, control, camera=cam, image_hz=100.0)
    cap = Capture()
    pipeline = Pipeline(cfg, cam)
    runner = Runner(ArraySource(ev, cam), pipeline, [panel, cap], control=control)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    browser = Browser(panel.port)

    def step(n: int = 1) -> None:
        for _ in range(n):
            k = len(cap.frames)
            control.step_once()
            wait_for(lambda: len(cap.frames) > k, what="one window")

    yield {"cam": cam, "cfg": cfg, "ev": ev, "control": control, "panel": panel, "cap": cap, "step": step,
           "browser": browser, "pipeline": pipeline}
    browser.close()
    control.stop()
    th.join(10)
    panel.stop()
    assert not th.is_alive()


def reference_decays(ev, cam, cfg, n: int, change_at: int | None, new_cfg: Config | None) -> list[np.ndarray]:
    pl = Pipeline(cfg, cam)
    out = []
    for i, w in enumerate(iter_windows(ArraySource(ev, cam).chunks(), cfg.perception.window_us)):
        if i == n:
            break
        if change_at is not None and i == change_at:
            pl.set_config(new_cfg)
        out.append(pl.step(w).decay.copy())
    return out


def test_panel_serves_loopback_only(live_run):
    panel = live_run["panel"]
    assert panel.url == f"http://127.0.0.1:{panel.port}/"
    assert panel.server.get_host() == "127.0.0.1"
    import urllib.request

    with urllib.request.urlopen(panel.url, timeout=10) as f:
        assert f.status == 200


def test_tau_change_reaches_the_pipeline_and_changes_the_next_decay_image(live_run):
    run = live_run
    step, panel, cap, browser = run["step"], run["panel"], run["cap"], run["browser"]
    step(12)
    uuid = panel.uuid_of("perception", "tau_ms")
    browser.set_value(uuid, 5.0)
    wait_for(lambda: any("tau_ms: 20.0 -> 5.0" in m for m in panel.messages), what="the panel to accept tau")
    # applied between two windows (a paused run loop applies it at once, before the next window)
    wait_for(lambda: len(cap.configs) == 1, what="on_config")
    assert len(cap.frames) == 12
    step(1)
    assert len(cap.configs) == 1
    t_us, applied, changed = cap.configs[0]
    assert applied.perception.tau_ms == 5.0 and changed == {"perception.tau_ms": (20.0, 5.0)}
    assert run["pipeline"].config.perception.tau_ms == 5.0
    idx, live = cap.frames[-1]
    assert idx == 12
    new_cfg = run["cfg"].replace(perception={"tau_ms": 5.0})
    changed_ref = reference_decays(run["ev"], run["cam"], run["cfg"], 13, 12, new_cfg)
    same_ref = reference_decays(run["ev"], run["cam"], run["cfg"], 13, None, None)
    np.testing.assert_allclose(live, changed_ref[12], rtol=1e-5, atol=1e-6)
    # a shorter time constant forgets faster: the image really changed
    assert np.abs(live - same_ref[12]).max() > 0.1 * same_ref[12].max()
    assert live.sum() < 0.8 * same_ref[12].sum()
    np.testing.assert_allclose(cap.frames[-2][1], same_ref[11], rtol=1e-5, atol=1e-6)


def test_out_of_range_value_is_refused_in_the_panel(live_run):
    run = live_run
    step, panel, cap, browser, control = run["step"], run["panel"], run["cap"], run["browser"], run["control"]
    step(3)
    uuid = panel.uuid_of("perception", "tau_ms")
    n_refused = len(panel.refused)
    browser.set_value(uuid, -4.0)
    wait_for(lambda: len(panel.refused) > n_refused, what="the refusal")
    assert "below its minimum" in panel.refused[-1]
    assert panel.handles[("perception", "tau_ms")].value == 20.0  # reverted in the panel
    # the browser is told: the field goes back to 20 and the message line explains why
    wait_for(lambda: {"value": 20.0} in browser.updates_for(uuid), what="the revert to reach the browser")
    msg_updates = browser.updates_for(panel._msg._impl.uuid)
    wait_for(lambda: any("refused" in str(u) for u in browser.updates_for(panel._msg._impl.uuid)),
             what="the refusal message in the browser")
    assert msg_updates is not None
    step(2)
    assert cap.configs == []  # nothing reached the run loop
    assert run["pipeline"].config.perception.tau_ms == 20.0
    # integers and cross-field checks are refused the same way
    browser.set_value(panel.uuid_of("perception", "open_kernel_px"), 99)
    wait_for(lambda: "above its maximum" in panel.refused[-1], what="kernel refusal")
    browser.set_value(panel.uuid_of("geometry", "n_rotors"), 0)
    wait_for(lambda: "n_rotors" in panel.refused[-1], what="rotor refusal")
    assert panel.config == run["cfg"]
    assert control.take_config() is None


def test_pid_gains_playback_and_save(live_run, tmp_path):
    run = live_run
    step, panel, cap, browser, control = run["step"], run["panel"], run["cap"], run["browser"], run["control"]
    step(2)
    browser.set_value(panel.uuid_of("control", "kp_yaw"), 2.25)
    browser.set_value(panel.uuid_of("control", "target_z_m"), 1.0)
    wait_for(lambda: cap.configs and cap.configs[-1][1].control.target_z_m == 1.0
             and cap.configs[-1][1].control.kp_yaw == 2.25, what="both changes to take effect")
    step(1)
    assert run["pipeline"].config.control.kp_yaw == 2.25 and panel.config.control.target_z_m == 1.0
    # buttons: a click is a GuiUpdateMessage with value True
    browser.send(GuiUpdateMessage(panel.button_uuid("pause"), {"value": True}))
    wait_for(lambda: not control.paused, what="resume")
    browser.send(GuiUpdateMessage(panel.button_uuid("pause"), {"value": True}))
    wait_for(lambda: control.paused, what="pause")
    browser.set_value(panel._speed._impl.uuid, 4.0)
    wait_for(lambda: control.speed == 4.0, what="speed")
    # save: a TOML file the command line accepts, with the tuned values
    panel._save_path.value = str(tmp_path / "tuned.toml")
    browser.send(GuiUpdateMessage(panel.button_uuid("save"), {"value": True}))
    wait_for(lambda: (tmp_path / "tuned.toml").is_file() and any("saved" in m for m in panel.messages),
             what="save")
    loaded = load_config(tmp_path / "tuned.toml")
    assert loaded.control.kp_yaw == 2.25 and loaded.control.target_z_m == 1.0
    assert loaded == panel.config
    # the panel shows the current images
    assert panel._img_decay.image.shape == (240, 320, 3) and panel._img_decay.image.max() > 0


def test_seek_restarts_the_run_loop(live_run):
    run = live_run
    step, panel, cap, browser = run["step"], run["panel"], run["cap"], run["browser"]
    step(6)
    panel._seek_s.value = 0.1
    browser.send(GuiUpdateMessage(panel.button_uuid("seek"), {"value": True}))
    wait_for(lambda: any("seek to 0.100" in m for m in panel.messages), what="seek request")
    wait_for(lambda: any(t.startswith("seek to") for t in cap.logs), what="the run loop to take the seek")
    step(1)
    t0 = int(run["ev"]["t"][0])
    assert cap.frames[-1][0] == 0  # the pipeline was reset, windows restart at the seek target
    assert abs(panel._t_us - (t0 + 100_000 + 5000)) <= 5000


def test_changes_are_logged_to_the_recording_on_the_pipeline_timeline(tmp_path):
    from evperiscope.viz import paths as P
    from evperiscope.viz.rerun_bridge import RerunObserver
    from test_viz_rerun import read_entities

    cam, cfg = default_camera(), Config()
    ev, _ = synthetic_events(0.1, cam, seed=4)
    control = RunControl(paused=True)
    bridge = RerunObserver(tmp_path / "tuned.rrd", image_every=5)
    panel = TuningPanel(cfg, control, camera=cam, bridge=bridge)
    cap = Capture()
    th = threading.Thread(target=Runner(ArraySource(ev, cam), Pipeline(cfg, cam), [bridge, panel, cap],
                                        control=control).run, daemon=True)
    th.start()
    browser = Browser(panel.port)
    try:
        for _ in range(4):
            k = len(cap.frames)
            control.step_once()
            wait_for(lambda: len(cap.frames) > k, what="a window")
        browser.set_value(panel.uuid_of("perception", "threshold_k"), 1.5)
        wait_for(lambda: len(cap.configs) == 1, what="the config to take effect")
        t_change = cap.configs[0][0]
        control.resume()
        th.join(20)
    finally:
        browser.close()
        control.stop()
        panel.stop()
    assert not th.is_alive()
    ents = read_entities(tmp_path / "tuned.rrd")
    texts = [(r["TextLog:text"][0], r["t"]) for r in ents[P.LOG_TUNING]["rows"]]
    applied = [t for t in texts if t[0].startswith("config: perception.threshold_k 1 -> 1.5")]
    assert applied and applied[0][1] == t_change * 1000  # ns, on the event-time timeline
    assert any("tuning panel request: perception.threshold_k 1.0 -> 1.5" in t for t, _ in texts)
    vals = [r["Scalars:scalars"][0] for r in ents[f"{P.TUNING}/perception/threshold_k"]["rows"]]
    assert vals == [1.0, 1.5]


def test_session_tune_prints_url_and_stops_the_panel(tmp_path):
    import io
    import urllib.error
    import urllib.request

    from evperiscope.errors import EVPeriscopeError
    from evperiscope.viz.session import build_observers

    out = io.StringIO()
    control = RunControl()
    obs = build_observers(tune=True, camera=default_camera(), config=Config(), control=control, hold=False,
                          stream=out, save_path=tmp_path / "t.toml")
    panel = next(o for o in obs if isinstance(o, TuningPanel))
    assert f"tuning panel at {panel.url}" in out.getvalue()
    with urllib.request.urlopen(panel.url, timeout=10) as f:
        assert f.status == 200
    for o in obs:
        o.close()
    with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
        urllib.request.urlopen(panel.url, timeout=3)
    with pytest.raises(EVPeriscopeError):
        build_observers(tune=True, config=Config(), control=None, hold=False, stream=out)
    with pytest.raises(EVPeriscopeError):
        build_observers(rrd=tmp_path / "x.rrd", image_every=0, hold=False, stream=out)


def _uuid_by_label(browser: Browser, label: str, kind: str | None = None, timeout_s: float = 20.0) -> str:
    """The uuid of a GUI element as a browser learns it: from the panel's own messages."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        with browser._lock:
            for m in browser.received:
                if (m.get("props") or {}).get("label") == label and (kind is None or m["type"] == kind):
                    return m["uuid"]
        time.sleep(0.05)
    raise AssertionError(f"the panel never showed an element labelled {label!r}")


def test_cli_run_tune_paused_end_to_end(tmp_path):
    """`evperiscope run REC --tune --paused --rrd`: a browser refuses / applies tau, steps, seeks, saves;
    the recording shows the change on the pipeline's timelines and the run continues with it."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    from evperiscope.io.base import open_source
    from evperiscope.viz import paths as P
    from test_viz_rerun import read_entities

    rec = Path(__file__).resolve().parents[1] / "recordings" / "hover-2m_0.2s.mcap"
    rrd, toml = tmp_path / "t.rrd", tmp_path / "tuned.toml"
    with open_source(rec) as src:
        t0 = src.quick_info().t_start_us
    proc = subprocess.Popen([sys.executable, "-m", "evperiscope", "run", str(rec), "--tune", "--paused", "--rrd",
                             str(rrd), "--image-every", "4", "--no-progress"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    browser = None
    try:
        wait_for(lambda: any("tuning panel at" in ln for ln in lines), 60, "the panel URL")
        port = int(re.search(r"tuning panel at http://127\.0\.0\.1:(\d+)/", "".join(lines)).group(1))
        browser = Browser(port)
        tau = _uuid_by_label(browser, "tau (ms)")
        pause = _uuid_by_label(browser, "Resume", "GuiButtonMessage")  # started paused
        msg_texts = lambda: " ".join(str(m) for m in browser.received)  # noqa: E731
        browser.set_value(tau, -1.0)
        wait_for(lambda: "below its minimum" in msg_texts(), what="the refusal in the browser")
        browser.set_value(tau, 8.0)
        wait_for(lambda: "tau_ms: 20.0 -> 8.0" in msg_texts(), what="the accepted change")
        browser.send(GuiUpdateMessage(_uuid_by_label(browser, "Single step", "GuiButtonMessage"), {"value": True}))
        wait_for(lambda: "window 0," in msg_texts(), what="one stepped window")
        browser.set_value(_uuid_by_label(browser, "seek to (s from start)"), 0.1)
        browser.send(GuiUpdateMessage(_uuid_by_label(browser, "Seek", "GuiButtonMessage"), {"value": True}))
        browser.set_value(_uuid_by_label(browser, "file"), str(toml))
        time.sleep(0.3)  # text updates are applied in order before the click
        browser.send(GuiUpdateMessage(_uuid_by_label(browser, "Save config", "GuiButtonMessage"), {"value": True}))
        wait_for(toml.is_file, what="the saved config")
        browser.send(GuiUpdateMessage(pause, {"value": True}))  # resume: the run goes to the end
        assert proc.wait(timeout=90) == 0, "".join(lines)
    finally:
        if browser is not None:
            browser.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(5)
    assert load_config(toml).perception.tau_ms == 8.0
    summary = [ln for ln in lines if " windows, " in ln][-1]
    assert summary.startswith("21 windows")  # 1 stepped + 20 after the seek to 0.1 s of 0.2 s
    ents = read_entities(rrd)
    rows = ents[P.LOG_TUNING]["rows"]
    applied = [r for r in rows if r["TextLog:text"][0] == "config: perception.tau_ms 20 -> 8"]
    request = [r for r in rows if r["TextLog:text"][0].startswith("tuning panel request: perception.tau_ms")]
    # made while paused before the first window: both at the recording's start, on both timelines
    assert applied and applied[0]["t"] == t0 * 1000 and applied[0]["window"] == 0
    assert request and request[0]["t"] == t0 * 1000 and request[0]["window"] == 0
    assert [r["Scalars:scalars"][0] for r in ents[f"{P.TUNING}/perception/tau_ms"]["rows"]] == [20.0, 8.0]
    assert any(r["TextLog:text"][0].startswith("seek to") for r in ents[P.LOG_RUN]["rows"])
    # a replay logs the commands the controller would send (the panel's PID gains act on them)
    assert len(ents[P.COMMAND]["rows"]) == 21
