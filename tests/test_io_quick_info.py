"""quick_info(): the time range and message counts from a bag's summary, without scanning the events.

The run loop and ``evperiscope run`` read it before the first window; ``evperiscope info`` keeps the exact
scan (``--quick`` for the summary). Checked against the exact ``info()`` on simulated and real bags, and
shown not to read the event stream (the scanning paths are made to fail).
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from _util import random_events, real_path
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as BagWriter

from evperiscope.config import Config
from evperiscope.errors import DataWarning
from evperiscope.events import rechunk_by_time
from evperiscope.io import cdr
from evperiscope.io.base import EventSource, SourceInfo, open_source
from evperiscope.io.ros2 import McapWriter, _Ros2EventSource
from evperiscope.observe import Observer
from evperiscope.pipeline import Pipeline
from evperiscope.runtime import Runner

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "hover-2m_0.2s.mcap"
W, H = 640, 480


def _no_scan(monkeypatch) -> None:
    """Make every path that reads the whole event stream fail."""
    def boom(*_a, **_k):
        raise AssertionError("the event stream was scanned")

    monkeypatch.setattr(_Ros2EventSource, "_scan_sorted", boom)
    monkeypatch.setattr(_Ros2EventSource, "info", boom)


def _write_events_mcap(path: Path, ev: np.ndarray, packet_us: int = 1000, chunk_size: int = 1 << 16,
                       extra_topic: bool = True) -> Path:
    with McapWriter(path, chunk_size=chunk_size) as w:
        for i, p in enumerate(rechunk_by_time(ev, packet_us)):
            w.write_events("/dvs/events", p, W, H)
            if extra_topic and i % 5 == 0:
                w.write_pose("/ground_truth/T_cam_body", int(p["t"][-1]), np.eye(4), "dvs")
    return path


def _exact(path) -> SourceInfo:
    with open_source(path) as src:
        return src.info()


def test_quick_info_matches_the_exact_time_range_without_scanning(tmp_path, monkeypatch):
    ev = random_events(120_000, seed=3, span_us=900_000)
    ev["x"][:40] = 700  # outside the sensor: the first events in range are later ones
    p = _write_events_mcap(tmp_path / "a.mcap", ev)
    exact = _exact(p)
    _no_scan(monkeypatch)
    with open_source(p) as src:
        q = src.quick_info()
    assert q.exact is False and exact.exact is True
    assert (q.t_start_us, q.t_end_us) == (exact.t_start_us, exact.t_end_us)
    assert (q.width, q.height, q.event_topic, q.format) == (W, H, "/dvs/events", "mcap")
    assert [(t.name, t.count) for t in q.topics] == [(t.name, t.count) for t in exact.topics]
    assert abs(q.n_events - exact.n_events) <= 0.02 * exact.n_events  # an estimate, close on a steady rate
    assert q.n_on == 0 and "estimate" in q.extra["quick"]["n_events"]


def test_quick_info_reads_only_two_chunks(tmp_path, monkeypatch):
    ev = random_events(200_000, seed=4, span_us=2_000_000)
    p = _write_events_mcap(tmp_path / "b.mcap", ev, chunk_size=1 << 15)
    with open(p, "rb") as fh:
        n_chunks = len(make_reader(fh).get_summary().chunk_indexes)
    assert n_chunks > 50
    from evperiscope.io import ros2

    calls = []
    real = ros2._chunk_messages
    monkeypatch.setattr(ros2, "_chunk_messages", lambda *a, **k: calls.append(1) or real(*a, **k))
    with open_source(p) as src:
        calls.clear()  # open() reads the first event message
        q = src.quick_info()
    assert len(calls) == 2
    assert q.t_end_us == int(ev["t"][-1]) + 1 and q.t_start_us == int(ev["t"][0])


def test_exact_info_is_preferred_once_computed(tmp_path):
    p = _write_events_mcap(tmp_path / "c.mcap", random_events(5000, seed=5, span_us=100_000))
    with open_source(p) as src:
        exact = src.info()
        assert src.quick_info() is exact


def test_cut_mcap_falls_back_to_the_scan_with_its_warning(tmp_path):
    data = SAMPLE.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with warnings.catch_warnings():
        warnings.simplefilter("always", DataWarning)
        with open_source(cut) as src:
            q = src.quick_info()
    assert q.exact is True and q.n_events > 0 and q.n_on > 0
    assert any("truncated MCAP" in w for w in q.warnings)
    assert q.extra["quick"]["time_range"].startswith("counted")


def test_unindexed_mcap_falls_back_to_the_scan(tmp_path):
    """An intact MCAP written without statistics or chunk index: the full scan decides."""
    ev = random_events(20_000, seed=6, span_us=200_000)
    p = tmp_path / "noindex.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh, index_types=IndexType.NONE, use_statistics=False, use_summary_offsets=False,
                   repeat_channels=False, repeat_schemas=False)
        w.start("ros2", "test")
        from evperiscope.io.ros2_msgs import schema_text

        sid = w.register_schema("dv_ros2_msgs/msg/EventArray", "ros2msg",
                                schema_text("dv_ros2_msgs/msg/EventArray").encode())
        cid = w.register_channel("/dvs/events", "cdr", sid)
        for p_ in rechunk_by_time(ev, 1000):
            t_ns = int(p_["t"][-1]) * 1000
            w.add_message(cid, t_ns, cdr.encode_event_array(p_, W, H, stamp_ns=int(p_["t"][0]) * 1000), t_ns)
        w.finish()
    with open_source(p) as src:
        q = src.quick_info()
    assert q.exact is True and q.n_events == ev.shape[0]
    assert (q.t_start_us, q.t_end_us) == (int(ev["t"][0]), int(ev["t"][-1]) + 1)


def test_db3_quick_info_through_the_sqlite_index(tmp_path, monkeypatch):
    ev = random_events(30_000, seed=7, span_us=600_000)
    bag = tmp_path / "bag"
    from evperiscope.io.ros2_msgs import typestore

    store = typestore()
    with BagWriter(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/dvs/events", "dv_ros2_msgs/msg/EventArray", typestore=store)
        for p_ in rechunk_by_time(ev, 2000):
            w.write(conn, int(p_["t"][-1]) * 1000,
                    cdr.encode_event_array(p_, W, H, stamp_ns=int(p_["t"][0]) * 1000))
    exact = _exact(bag)
    _no_scan(monkeypatch)
    with open_source(bag) as src:
        q = src.quick_info()
    assert q.exact is False and q.format == "ros2-db3"
    assert (q.t_start_us, q.t_end_us) == (exact.t_start_us, exact.t_end_us)
    assert q.extra["event_messages"] == 300
    assert abs(q.n_events - exact.n_events) <= 0.1 * exact.n_events


@pytest.mark.parametrize("rel", ["ros2_event_camera/test_events_1/test_events_1.db3",
                                 "ros2_event_camera/test_events_2/test_events_2_0.mcap"])
def test_real_event_packet_bags_same_time_range(rel):
    """evt3 (camera clock anchored on the first header stamp) in sqlite, libcaer_cmp in MCAP."""
    p = real_path(rel)
    exact = _exact(p)
    with open_source(p) as src:
        q = src.quick_info()
    assert q.exact is False and q.encoding == exact.encoding
    assert (q.t_start_us, q.t_end_us) == (exact.t_start_us, exact.t_end_us)
    assert q.extra["event_messages"] == {"test_events_1.db3": 517, "test_events_2_0.mcap": 100}[p.name]


def test_base_class_default_is_the_exact_info():
    class Tiny(EventSource):
        def chunks(self, t_start_us=None, t_end_us=None):
            return iter(())

        def info(self):
            return SourceInfo(path="x", format="tiny", n_events=3)

    q = Tiny("x").quick_info()
    assert q.exact is True and q.n_events == 3


class _Start(Observer):
    def __init__(self) -> None:
        self.source = None

    def on_start(self, info) -> None:
        self.source = info.source


def test_runner_starts_from_the_summary_not_a_scan(monkeypatch):
    from evperiscope.camera import default_camera

    _no_scan(monkeypatch)
    obs = _Start()
    with open_source(SAMPLE) as s:
        cam = s.camera_info() or default_camera()
    out = Runner(open_source(SAMPLE), Pipeline(Config(), cam), [obs]).run()
    assert obs.source is not None and obs.source.exact is False
    assert out["windows"] == 40 and out["t_first_us"] == obs.source.t_start_us


def test_cli_run_header_and_info_quick(tmp_path):
    r = subprocess.run([sys.executable, "-m", "evperiscope", "run", str(SAMPLE), "--no-progress", "--start", "0.1"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    head = r.stderr.splitlines()[0]
    assert "83 event messages (about" in head and "over 0.20 s" in head
    assert r.stderr.splitlines()[-1].startswith("20 windows")  # --start 0.1 of 0.2 s, from the summary's start
    q = subprocess.run([sys.executable, "-m", "evperiscope", "info", "--quick", str(SAMPLE)],
                       capture_output=True, text=True, timeout=120)
    assert q.returncode == 0, q.stderr
    assert "events       about " in q.stdout and "(0.199803 s)" in q.stdout
    e = subprocess.run([sys.executable, "-m", "evperiscope", "info", str(SAMPLE)],
                       capture_output=True, text=True, timeout=120)
    assert f"events       {_exact(SAMPLE).n_events:,}  (ON" in e.stdout  # the exact count stays the default
