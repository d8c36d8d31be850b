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
from evperiscope.io.prophesee import write_raw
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
    from evperiscope.io.ros2 import mcap_file

    calls = []
    real = mcap_file._chunk_messages
    monkeypatch.setattr(mcap_file, "_chunk_messages", lambda *a, **k: calls.append(1) or real(*a, **k))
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
        from evperiscope.io.ros2.messages import schema_text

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
    from evperiscope.io.ros2.messages import typestore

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
    # per byte of the topic (MCAP chunk index, sqlite blob lengths), not per message (the db3's first and
    # last packets are small). evt3's bytes per event vary with the scene (vectorized events, time words):
    # the db3 within 20 %; the MCAP (libcaer_cmp) within 1 %
    assert "events per byte" in q.extra["quick"]["n_events"]
    tol = {"test_events_1.db3": 0.2, "test_events_2_0.mcap": 0.01}[p.name]
    assert abs(q.n_events - exact.n_events) <= tol * exact.n_events, (q.n_events, exact.n_events)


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


# ---------------------------------------------------------------- HDF5, Prophesee RAW, AEDAT4
RAW_REAL = ["prophesee_raw/evt2_640x480_sparks.raw", "prophesee_raw/evt3_1280x720_street.raw"]
AEDAT4_REAL = "dvxplorer_aedat4/dvxplorer_320x240_person.aedat4"


def _counting_open(monkeypatch, module) -> list[int]:
    """Count the bytes ``module`` reads through ``open`` (one list item per read call)."""
    import builtins

    got: list[int] = []

    class Counting:
        def __init__(self, fh) -> None:
            self._fh = fh

        def read(self, *a):
            data = self._fh.read(*a)
            got.append(len(data))
            return data

        def readline(self, *a):
            data = self._fh.readline(*a)
            got.append(len(data))
            return data

        def __getattr__(self, name):
            return getattr(self._fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._fh.close()

    monkeypatch.setattr(module, "open", lambda *a, **k: Counting(builtins.open(*a, **k)), raising=False)
    return got


def _quick_and_exact(path, **quick_kw) -> tuple[SourceInfo, SourceInfo]:
    with open_source(path) as src:
        q = src.quick_info(**quick_kw)
    return q, _exact(path)


def _same_range(q: SourceInfo, exact: SourceInfo, tol: float = 0.1) -> None:
    assert q.exact is False and exact.exact is True
    assert (q.width, q.height, q.format) == (exact.width, exact.height, exact.format)
    assert (q.t_start_us, q.t_end_us) == (exact.t_start_us, exact.t_end_us)
    assert abs(q.n_events - exact.n_events) <= tol * exact.n_events
    assert q.n_on == 0 and set(q.extra["quick"]) == {"n_events", "time_range"}


@pytest.mark.parametrize("rel", RAW_REAL)
@pytest.mark.parametrize("head", [1 << 20, 1 << 14])
def test_real_raw_quick_matches_the_scan(rel, head):
    """The default first block (the whole EVT 3 file) and a small one (the tail is decoded apart)."""
    p = real_path(rel)
    q, exact = _quick_and_exact(p, head_bytes=head, probe_bytes=1 << 14)
    assert q.encoding == exact.encoding
    if head < p.stat().st_size:
        assert "estimate" in q.extra["quick"]["n_events"]
    _same_range(q, exact, tol=0.05)


def test_real_aedat4_quick_from_the_data_table(monkeypatch):
    from evperiscope.io.aedat4 import Aedat4EventSource

    p = real_path(AEDAT4_REAL)
    exact = _exact(p)
    monkeypatch.setattr(Aedat4EventSource, "_raw_chunks", lambda *a, **k: pytest.fail("events were read"))
    monkeypatch.setattr(Aedat4EventSource, "info", lambda *a, **k: pytest.fail("info() was called"))
    with open_source(p) as src:
        q = src.quick_info()
    _same_range(q, exact, tol=0.0)  # NumElements per packet: the exact count when all events are in the sensor
    assert q.extra["n_imu"] == exact.extra["n_imu"] == 475 and q.extra["event_packets"] == 59
    assert [(t.name, t.count) for t in q.topics] == [(t.name, t.count) for t in exact.topics]


def test_written_aedat4_quick(tmp_path):
    """The last events outside the sensor: the table's TimestampEnd still counts them (within the last packet)."""
    from evperiscope.io.aedat4 import write_aedat4

    ev = random_events(20_000, seed=11, span_us=400_000)
    p = tmp_path / "a.aedat4"
    write_aedat4(p, ev, W, H)
    _same_range(*_quick_and_exact(p), tol=0.0)
    ev["x"][-3:] = 700
    write_aedat4(p, ev, W, H)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        q, exact = _quick_and_exact(p)
    assert q.t_start_us == exact.t_start_us and 0 < q.t_end_us - exact.t_end_us <= 400_000
    assert q.t_end_us == int(ev["t"][-1]) + 1 and q.n_events == 20_000 and exact.n_events == 19_997


def test_aedat4_without_table_falls_back_and_cut_file_keeps_its_packets(tmp_path):
    import struct

    from evperiscope.io.aedat4_file import fb_field, read_data_table, read_header

    p = real_path(AEDAT4_REAL)
    data = bytearray(p.read_bytes())
    hdr = read_header(p)
    pos, fb = hdr.table_pos, hdr.fb
    struct.pack_into("<q", data, 18 + fb_field(fb, struct.unpack_from("<I", fb, 0)[0], 1), -1)
    none = tmp_path / "notable.aedat4"
    none.write_bytes(bytes(data[:pos]))  # dataTablePosition -1, no table: the packets are walked
    with open_source(none) as src:
        q = src.quick_info()
    assert q.exact is True and q.n_events == 111_954 and q.extra["quick"]["n_events"].startswith("counted")
    cut = tmp_path / "cut.aedat4"
    cut.write_bytes(p.read_bytes()[:len(data) - 10])  # inside the table: every packet is there
    for call in ("info", "quick_info"):
        with warnings.catch_warnings():
            warnings.simplefilter("error", DataWarning)
            with open_source(cut) as src:
                got = getattr(src, call)()
        assert got.exact is True and got.n_events == 111_954 and got.extra["n_imu"] == 475
    rows = read_data_table(p, hdr)
    whole = rows[rows["offset"] + rows["size"] <= pos - 5]  # the packets before the cut one
    cut.write_bytes(p.read_bytes()[:pos - 5])
    for call in ("info", "quick_info"):  # what the file holds, and one warning naming the cut
        with pytest.warns(DataWarning, match="truncated or corrupt AEDAT4 file: a packet cut off"):
            with open_source(cut) as src:
                got = getattr(src, call)()
        assert got.n_events == int(whole["n"][whole["stream"] == 0].sum()) > 100_000
        assert got.extra["n_imu"] == int(whole["n"][whole["stream"] == 2].sum())


def test_hdf5_quick_reads_only_the_end_rows(tmp_path, monkeypatch):
    from evperiscope.io.hdf5 import Hdf5EventSource, write_hdf5

    ev = random_events(200_000, seed=12, span_us=2_000_000)
    ev["x"][:5] = 900  # outside the sensor at both ends: the in-sensor range is what info() reports
    ev["y"][-7:] = 900
    p = tmp_path / "a.h5"
    write_hdf5(p, ev, W, H)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        exact = _exact(p)
    rows = []
    real = Hdf5EventSource._read
    monkeypatch.setattr(Hdf5EventSource, "_read", lambda self, i, j: rows.append(j - i) or real(self, i, j))
    monkeypatch.setattr(Hdf5EventSource, "info", lambda *a, **k: pytest.fail("info() was called"))
    with open_source(p) as src:
        q = src.quick_info()
    assert sum(rows) <= 2 * 4096
    _same_range(q, exact, tol=0.001)
    assert q.n_events == 200_000 and exact.n_events == 200_000 - 12


@pytest.mark.parametrize("evt", ["2.0", "3.0"])
def test_written_raw_quick_chains_the_counter_rollovers(tmp_path, evt):
    """60 s of EVT 3 crosses the 16.7 s counter three times: the probes between head and tail chain it."""
    ev = random_events(400_000, seed=13, t0=5_000, span_us=60_000_000)
    p = tmp_path / "a.raw"
    write_raw(p, ev, W, H, evt)
    q, exact = _quick_and_exact(p, head_bytes=1 << 16)
    _same_range(q, exact, tol=0.02)
    assert exact.t_end_us == int(ev["t"][-1]) + 1
    probes = int(q.extra["quick"]["time_range"].split("chained over ")[1].split()[0])
    assert probes == 0 if evt == "2.0" else probes >= 3


def test_raw_quick_reads_a_small_part_of_a_large_file(tmp_path, monkeypatch):
    from evperiscope.io import prophesee

    ev = random_events(2_000_000, seed=14, t0=0, span_us=20_000_000)
    p = tmp_path / "big.raw"
    write_raw(p, ev, W, H, "3.0")
    size = p.stat().st_size
    got = _counting_open(monkeypatch, prophesee)
    with open_source(p) as src:
        got.clear()  # open() reads the header
        q = src.quick_info()
        quick_bytes = sum(got)
        got.clear()
        exact = src.info()
    assert sum(got) >= size - 200  # the counter sees the scan's reads
    assert quick_bytes < 0.3 * size, (quick_bytes, size)
    _same_range(q, exact, tol=0.02)


def test_raw_quick_on_a_cut_or_corrupt_file_falls_back_to_the_scan(tmp_path):
    p = real_path(RAW_REAL[0])
    data = p.read_bytes()
    cut = tmp_path / "cut.raw"
    cut.write_bytes(data[: len(data) * 2 // 3 + 1])  # a partial last word
    with pytest.warns(DataWarning, match="partial word"):
        with open_source(cut) as src:
            q = src.quick_info()
    assert q.exact is True and q.extra["quick"]["n_events"] == "counted (file ends in a partial word)"
    bad = tmp_path / "bad.raw"
    noise = np.random.default_rng(15).integers(0, 256, 70_000, dtype=np.uint8).tobytes()
    bad.write_bytes(data[:-70_000] + noise)  # garbage at the end: the tail's times do not chain
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        with open_source(bad) as src:
            q = src.quick_info(head_bytes=1 << 16)
        exact = _exact(bad)
    assert q.exact is True and (q.t_start_us, q.t_end_us, q.n_events) == (exact.t_start_us, exact.t_end_us,
                                                                          exact.n_events)


def test_cli_run_and_info_quick_on_a_real_raw():
    p = real_path(RAW_REAL[0])
    r = subprocess.run([sys.executable, "-m", "evperiscope", "run", str(p), "--detect-only", "--rotors", "2",
                        "--no-progress"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    head = r.stderr.splitlines()[0]
    assert "prophesee-raw, about 521,830 events over 0.10 s" in head and "event messages" not in head
    assert r.stderr.splitlines()[-1].startswith("20 windows, 521252 events")
    q = subprocess.run([sys.executable, "-m", "evperiscope", "info", "--quick", str(p)],
                       capture_output=True, text=True, timeout=120)
    assert q.returncode == 0, q.stderr
    assert "events       about 521,830" in q.stdout and "(0.095872 s)" in q.stdout
