"""Live DV network source over loopback: a dv-processing NetworkWriter in a subprocess streams known events.

The writer process (``_WRITER``) loads a seeded event set from a .npy file,
listens on 127.0.0.1, prints READY, waits for "go" on stdin (sent once the
source is connected: a NetworkWriter sends only to the clients it has),
writes the batches and then either exits (the writer disconnects) or, with
``hold``, waits for stdin to close.
"""

from __future__ import annotations

import _thread
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from evperiscope.errors import DataWarning, InputError
from evperiscope.events import EVENT_DTYPE, concat, iter_windows
from evperiscope.io.base import open_source
from evperiscope.io.live import DvNetworkSource

pytestmark = pytest.mark.timeout(40)

W, H = 320, 240

_WRITER = r"""
import sys, time
from collections import deque
import numpy as np
import dv_processing as dv

port, path, sleep_s, mode = int(sys.argv[1]), sys.argv[2], float(sys.argv[3]), sys.argv[4]
width, height = int(sys.argv[5]), int(sys.argv[6])
data = np.load(path)
ev, cuts = data["ev"], data["cuts"]
w = dv.io.NetworkWriter("127.0.0.1", port, dv.io.Stream.EventStream(0, "events", "LoopbackCam", (width, height)))
print("READY", flush=True)
if sys.stdin.readline().strip() != "go":
    sys.exit(2)
deadline = time.time() + 10
while w.getClientCount() < 1 and time.time() < deadline:
    time.sleep(0.005)
for a, b in zip(cuts[:-1], cuts[1:]):
    s = dv.EventStore()
    part = ev[a:b]
    deque(map(s.push_back, part["t"].tolist(), part["x"].tolist(), part["y"].tolist(),
              (part["p"] > 0).tolist()), maxlen=0)
    w.writeEvents(s)
    if sleep_s:
        time.sleep(sleep_s)
deadline = time.time() + 10
while w.getQueuedPacketCount() > 0 and time.time() < deadline:
    time.sleep(0.005)
time.sleep(0.1)
print("SENT", flush=True)
if mode == "hold":
    sys.stdin.readline()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _events(seed: int, n_batches: int, per_batch: int, batch_us: int, t0: int = 1_700_000_000_000_000,
            n_outside: int = 0, overlap_us: int = 0):
    """Seeded batches: each batch time-sorted over its own ``batch_us``; optionally overlapping the previous one."""
    rng = np.random.default_rng(seed)
    parts = []
    for b in range(n_batches):
        lo = t0 + b * batch_us - (overlap_us if b else 0)
        t = np.sort(rng.integers(lo, t0 + (b + 1) * batch_us, per_batch)).astype(np.int64)
        e = np.empty(per_batch, dtype=EVENT_DTYPE)
        e["t"] = t
        e["x"] = rng.integers(0, W, per_batch)
        e["y"] = rng.integers(0, H, per_batch)
        e["p"] = rng.integers(0, 2, per_batch)
        parts.append(e)
    ev = np.concatenate(parts)
    if n_outside:
        idx = rng.choice(ev.shape[0], n_outside, replace=False)
        ev["x"][idx[: n_outside // 2]] = W + rng.integers(0, 50, n_outside // 2)
        ev["y"][idx[n_outside // 2:]] = H + rng.integers(0, 50, n_outside - n_outside // 2)
    cuts = np.arange(0, ev.shape[0] + 1, per_batch)
    return ev, cuts


class _Writer:
    """The writer subprocess; always killed in close()."""

    def __init__(self, tmp_path, ev, cuts, sleep_s=0.02, mode="exit", size=(W, H)):
        self.port = _free_port()
        f = tmp_path / f"ev_{self.port}.npz"
        np.savez(f, ev=ev, cuts=cuts)
        self.proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(self.port), str(f), str(sleep_s), mode,
                                      str(size[0]), str(size[1])],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self._expect("READY", 20)

    @property
    def url(self) -> str:
        return f"dv://127.0.0.1:{self.port}"

    def _expect(self, word, timeout_s):
        out = {}

        def rd():
            out["line"] = self.proc.stdout.readline().strip()

        th = threading.Thread(target=rd, daemon=True)
        th.start()
        th.join(timeout_s)
        if out.get("line") != word:
            raise AssertionError(f"writer did not say {word} (got {out.get('line')!r}, rc {self.proc.poll()})")

    def go(self):
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def wait_sent(self, timeout_s=20):
        self._expect("SENT", timeout_s)

    def close(self):
        try:
            if self.proc.stdin and not self.proc.stdin.closed:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


@pytest.fixture
def writer_factory(tmp_path):
    made = []

    def make(*a, **kw):
        w = _Writer(tmp_path, *a, **kw)
        made.append(w)
        return w

    yield make
    for w in made:
        w.proc.kill()
        w.close()


def _inside(ev):
    return ev[(ev["x"] < W) & (ev["y"] < H)]


def _sorted(ev):
    return ev[np.lexsort((ev["p"], ev["y"], ev["x"], ev["t"]))]


def test_receives_exactly_the_written_events_and_windows(writer_factory):
    ev, cuts = _events(seed=7, n_batches=8, per_batch=3000, batch_us=4000, n_outside=40, overlap_us=300)
    ev["x"][-1], ev["y"][-1] = 5, 6  # inside: the last packet is one event (a layout numba compiles separately)
    cuts = np.concatenate((cuts[:-1], [cuts[-1] - 1, cuts[-1]]))
    wr = writer_factory(ev, cuts, sleep_s=0.02)
    src = open_source(wr.url, max_latency_ms=None)
    assert isinstance(src, DvNetworkSource)
    got = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        with src:
            assert (src.width, src.height) == (W, H)
            assert src.info().extra["camera"] == "LoopbackCam"
            wr.go()
            for ch in src.chunks():
                assert ch.dtype == EVENT_DTYPE
                got.append(ch)
    rec = concat(got)
    want = _inside(ev)
    # time-sorted across the overlapping batches, nothing outside the sensor, nothing lost
    assert np.all(np.diff(rec["t"]) >= 0)
    assert rec.shape[0] == want.shape[0], src.stop_reason
    np.testing.assert_array_equal(_sorted(rec), _sorted(want))
    assert src.stats.out_of_bounds == 40
    assert src.stats.reordered > 0 and src.stats.dropped_late == 0
    assert src.stats.events_dropped == 0 and src.stats.packets_received == 9
    # the writer left: the stream ended by itself, with a warning
    assert src.stop_reason == "disconnected"
    msgs = [str(w.message) for w in caught]
    assert any("writer disconnected" in m for m in msgs), msgs
    assert any("outside the sensor" in m for m in msgs), msgs
    # exact windows, independent of how the network packetized the events
    ref_sorted = want[np.argsort(want["t"], kind="stable")]
    wins = list(iter_windows([rec], 5000))
    ref = list(iter_windows([ref_sorted], 5000))
    assert len(wins) == len(ref) == (int(want["t"].max()) - int(want["t"].min())) // 5000 + 1
    for a, b in zip(wins, ref):
        assert (a.t0_us, a.t1_us) == (b.t0_us, b.t1_us)
        np.testing.assert_array_equal(_sorted(a.events), _sorted(b.events))
    inf = src.info()
    assert inf.n_events == want.shape[0] and inf.n_on == int(np.count_nonzero(want["p"]))
    assert inf.t_start_us == int(want["t"].min()) and inf.t_end_us == int(want["t"].max()) + 1
    assert inf.extra["connected"] is False and inf.extra["events_dropped"] == 0


def test_dropping_policy_keeps_a_slow_consumer_real_time(writer_factory):
    # 300 packets of 5 ms written much faster than real time; the consumer sleeps 50 ms per chunk
    ev, cuts = _events(seed=11, n_batches=300, per_batch=200, batch_us=5000)
    wr = writer_factory(ev, cuts, sleep_s=0.0005)
    got = []
    with open_source(wr.url, max_latency_ms=40, reorder_buffer_us=0) as src:
        wr.go()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DataWarning)
            for ch in src.chunks():
                got.append(ch)
                time.sleep(0.05)
        inf = src.info()
    st = src.stats
    assert st.packets_dropped > 0 and st.events_dropped == st.packets_dropped * 200
    delivered = sum(c.shape[0] for c in got)
    assert delivered + st.events_dropped == ev.shape[0]  # every event either delivered or counted as dropped
    # the queue never held more than the limit (+ one packet: the newest is always kept) ...
    assert 0 < st.max_backlog_ms <= 40 + 5
    # ... so the delivered stream has gaps where old packets went, and still ends with the newest events
    rec = concat(got)
    assert np.all(np.diff(rec["t"]) >= 0)
    assert int(np.diff(rec["t"]).max()) > 5000  # longer than a packet: whole packets are missing
    assert int(rec["t"][-1]) == int(ev["t"].max())
    assert inf.extra["events_dropped"] == st.events_dropped and inf.extra["packets_dropped"] == st.packets_dropped
    assert inf.warnings and "dropped" in inf.warnings[0]
    assert any("to stay real time" in str(w.message) for w in caught)


def test_without_limit_a_slow_consumer_gets_everything(writer_factory):
    ev, cuts = _events(seed=12, n_batches=60, per_batch=200, batch_us=5000)
    wr = writer_factory(ev, cuts, sleep_s=0.0005)
    with open_source(wr.url, max_latency_ms=None) as src:
        wr.go()
        n = 0
        with pytest.warns(DataWarning, match="writer disconnected"):
            for ch in src.chunks():
                n += ch.shape[0]
                time.sleep(0.05)
    assert n == ev.shape[0] and src.stats.events_dropped == 0


def test_close_and_ctrl_c_stop_a_connected_stream(writer_factory):
    ev, cuts = _events(seed=3, n_batches=3, per_batch=500, batch_us=5000)
    wr = writer_factory(ev, cuts, sleep_s=0.0, mode="hold")
    # Ctrl-C while chunks() waits for events: the stream ends quietly, no exception
    src = open_source(wr.url, max_latency_ms=None, reorder_buffer_us=0)
    with src:
        wr.go()
        wr.wait_sent()
        timer = threading.Timer(0.5, _thread.interrupt_main)
        timer.start()
        t0 = time.monotonic()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", DataWarning)  # an asked-for stop is not a data problem
                n = sum(ch.shape[0] for ch in src.chunks())
        finally:
            timer.cancel()
        assert src.stop_reason == "interrupted"
        assert n == ev.shape[0]
        assert 0.4 < time.monotonic() - t0 < 5
    assert not src.connected and src._thread is None
    # close() from another thread while the consumer waits
    src2 = open_source(wr.url, max_latency_ms=None)
    src2.open()
    assert wr.proc.poll() is None  # the writer is still there: nothing disconnected
    threading.Timer(0.3, src2.close).start()
    t0 = time.monotonic()
    assert sum(ch.shape[0] for ch in src2.chunks()) == 0  # connected after the writer sent: nothing new
    assert time.monotonic() - t0 < 5 and src2.stop_reason == "closed"


def test_t_end_stops_the_stream(writer_factory):
    ev, cuts = _events(seed=5, n_batches=10, per_batch=400, batch_us=5000)
    wr = writer_factory(ev, cuts, sleep_s=0.005, mode="hold")
    t_end = int(ev["t"][0]) + 22_000
    with open_source(wr.url, max_latency_ms=None) as src:
        wr.go()
        rec = concat(list(src.chunks(t_end_us=t_end)))
        assert src.stop_reason == "t_end"
    np.testing.assert_array_equal(_sorted(rec), _sorted(ev[ev["t"] < t_end]))


def test_refused_and_not_a_dv_stream_are_one_line_errors():
    port = _free_port()
    with pytest.raises(InputError, match="connection refused") as ei:
        with open_source(f"dv://127.0.0.1:{port}"):
            pass
    assert "\n" not in str(ei.value)
    # a server that accepts and says nothing (a web server, say) must not hang the reader
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    conns = []
    th = threading.Thread(target=lambda: conns.append(srv.accept()[0]), daemon=True)
    th.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(InputError, match="not a DV event stream") as ei:
            with open_source(f"tcp://:{srv.getsockname()[1]}", connect_timeout_s=0.5):
                pass
        assert time.monotonic() - t0 < 3 and "\n" not in str(ei.value)
    finally:
        for c in conns:
            c.close()
        srv.close()


SAMPLE = Path(__file__).resolve().parents[1] / "recordings" / "hover-2m_0.2s.mcap"


class _Collect:
    """An observer keeping every WindowResult; optionally starts the writer once the source is connected."""

    def __init__(self, on_start=None):
        self.frames = []
        self._on_start = on_start

    def on_start(self, info):
        self.info = info
        if self._on_start:
            self._on_start()

    def on_window(self, frame):
        self.frames.append(frame.result)

    def on_log(self, *a):
        pass

    def on_config(self, *a):
        pass

    def close(self):
        pass


def test_runner_on_a_live_stream_matches_the_recording(writer_factory):
    """The complete pipeline on live events gives the same window results as on the recording itself."""
    from evperiscope.pipeline import Pipeline
    from evperiscope.runtime import Runner

    if not SAMPLE.exists():
        pytest.skip(f"sample recording {SAMPLE} absent")
    with open_source(SAMPLE) as src:
        ev = concat(list(src.chunks()))
        cam = src.camera_info()
    rng = np.random.default_rng(4)
    t = ev["t"]
    edges = int(t[0]) + np.cumsum(rng.integers(1000, 4000, 200))  # packets of 1-4 ms, not window-aligned
    cuts = np.unique(np.concatenate(([0], np.searchsorted(t, edges[edges < t[-1]]), [t.shape[0]])))
    wr = writer_factory(ev, cuts, sleep_s=0.002, size=(cam.width, cam.height))
    live = _Collect(on_start=wr.go)  # the source is connected: start streaming
    with pytest.warns(DataWarning, match="writer disconnected"):
        summary = Runner(open_source(wr.url, max_latency_ms=None), Pipeline(camera=cam), [live]).run()
    assert live.info.source.extra["live"] and live.info.source.width == cam.width
    rec = _Collect()
    ref_summary = Runner(open_source(SAMPLE), Pipeline(camera=cam), [rec]).run()
    ref = rec.frames
    assert summary["events"] == ref_summary["events"] == ev.shape[0]
    assert len(live.frames) == len(ref) == summary["windows"]
    assert sum(r.pose_valid for r in ref) > len(ref) // 2  # the UAV is tracked: a meaningful comparison
    for a, b in zip(live.frames, ref):
        assert (a.t0_us, a.n_events, a.track_state, a.pose_valid) == (b.t0_us, b.n_events, b.track_state, b.pose_valid)
        if b.T_cam_body is not None:
            np.testing.assert_allclose(a.T_cam_body, b.T_cam_body, atol=1e-9)


def test_cli_run_on_a_live_stream_writes_the_recordings_trajectory(writer_factory, monkeypatch, tmp_path, capsys):
    """`evperiscope run dv://...` (which opens the source for info, closes it, then runs): same TUM as the file."""
    from evperiscope.cli.main import main

    if not SAMPLE.exists():
        pytest.skip(f"sample recording {SAMPLE} absent")
    with open_source(SAMPLE) as src:
        ev = concat(list(src.chunks()))
    cuts = np.unique(np.concatenate((np.arange(0, ev.shape[0], 7000), [ev.shape[0]])))
    wr = writer_factory(ev, cuts, sleep_s=0.002, size=(640, 480))
    opens = []
    orig_open = DvNetworkSource.open

    def counting_open(self):
        orig_open(self)
        opens.append(self.url)
        if len(opens) == 2:  # the Runner's session (the first one only read the sensor size): stream now
            wr.go()

    monkeypatch.setattr(DvNetworkSource, "open", counting_open)
    live_tum, file_tum = tmp_path / "live.txt", tmp_path / "file.txt"
    with pytest.warns(DataWarning, match="writer disconnected"):
        rc = main(["run", wr.url, "--export-tum", str(live_tum), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert len(opens) == 2
    assert main(["run", str(SAMPLE), "--export-tum", str(file_tum), "--no-progress"]) == 0
    capsys.readouterr()
    live_rows = [ln for ln in live_tum.read_text().splitlines() if not ln.startswith("#")]
    file_rows = [ln for ln in file_tum.read_text().splitlines() if not ln.startswith("#")]
    assert len(file_rows) > 20 and live_rows == file_rows
