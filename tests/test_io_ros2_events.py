"""ROS 2 event sources: round trips, bags written by rosbags, real files, bad input, bounded memory."""

from __future__ import annotations

import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from evperiscope.errors import DataWarning, InputError
from evperiscope.events import EVENT_DTYPE, iter_windows, make_events, rechunk_by_time
from evperiscope.io.base import open_source
from evperiscope.io.ros2 import Db3EventSource, McapEventSource, McapWriter

ARRAY_TYPES = ["dv_ros2_msgs/msg/EventArray", "dvs_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray"]
T0 = 1_700_000_000_000_000
W, H = 640, 480


def _events(seed: int, n: int, span_us: int = 300_000, width: int = W, height: int = H) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(T0, T0 + span_us, n))
    return make_events(rng.integers(0, width, n), rng.integers(0, height, n), t, rng.integers(0, 2, n))


def _read_all(src) -> np.ndarray:
    with src:
        chunks = list(src.chunks())
    return np.concatenate(chunks) if chunks else np.empty(0, EVENT_DTYPE)


def _write_mcap(path: Path, ev: np.ndarray, packet_us: int, msgtype: str = ARRAY_TYPES[0], **kw) -> Path:
    with McapWriter(path, **kw) as w:
        for p in rechunk_by_time(ev, packet_us):
            w.write_events("/dvs/events", p, W, H, msgtype=msgtype)
    return path


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("msgtype", ARRAY_TYPES)
def test_round_trip_exact_each_event_array_type(tmp_path, msgtype):
    ev = _events(1, 30_000)
    p = _write_mcap(tmp_path / "a.mcap", ev, 2000, msgtype)
    with McapEventSource(p) as src:
        assert (src.width, src.height) == (W, H)
        assert src.msgtype == msgtype and src.topic == "/dvs/events"
    got = _read_all(McapEventSource(p))
    np.testing.assert_array_equal(got, ev)
    info = McapEventSource(p).info()
    assert info.n_events == ev.shape[0] and info.n_on == int((ev["p"] == 1).sum())
    assert info.n_off == int((ev["p"] == 0).sum()) and info.n_triggers == 0
    assert (info.t_start_us, info.t_end_us) == (int(ev["t"][0]), int(ev["t"][-1]) + 1)
    assert (info.width, info.height) == (W, H) and info.encoding == msgtype
    assert [(t.name, t.msgtype, t.count) for t in info.topics] == [
        ("/dvs/events", msgtype, len(list(rechunk_by_time(ev, 2000))))]


def test_windows_identical_whatever_the_packet_size(tmp_path):
    ev = _events(2, 40_000, span_us=400_000)
    results = []
    for packet_us in (1000, 3000, 100_000):
        p = _write_mcap(tmp_path / f"p{packet_us}.mcap", ev, packet_us)
        with McapEventSource(p, chunk_events=7_000) as src:
            wins = [(w.index, w.t0_us, w.t1_us, w.events.copy()) for w in iter_windows(src.chunks(), 5000)]
        results.append(wins)
    ref = results[0]
    assert len(ref) == 80 and sum(len(w[3]) for w in ref) == ev.shape[0]
    for other in results[1:]:
        assert len(other) == len(ref)
        for a, b in zip(ref, other):
            assert a[:3] == b[:3]
            np.testing.assert_array_equal(a[3], b[3])


def test_half_open_time_range_and_chunk_size(tmp_path):
    ev = _events(3, 20_000)
    p = _write_mcap(tmp_path / "r.mcap", ev, 4000)
    a, b = T0 + 50_000, T0 + 120_000
    with McapEventSource(p, chunk_events=1000) as src:
        chunks = list(src.chunks(a, b))
    assert all(c.shape[0] <= 1000 for c in chunks)
    got = np.concatenate(chunks)
    np.testing.assert_array_equal(got, ev[(ev["t"] >= a) & (ev["t"] < b)])
    # an event exactly at t_end is excluded, one exactly at t_start included
    t_mid = int(ev["t"][ev.shape[0] // 2])
    with McapEventSource(p) as src:
        left = np.concatenate(list(src.chunks(None, t_mid)))
        right = np.concatenate(list(src.chunks(t_mid, None)))
    assert left["t"].max() < t_mid and right["t"].min() == t_mid
    assert left.shape[0] + right.shape[0] == ev.shape[0]


def test_open_source_dispatch_mcap_and_directory(tmp_path):
    ev = _events(4, 1000)
    bagdir = tmp_path / "bag"
    bagdir.mkdir()
    _write_mcap(bagdir / "bag_0.mcap", ev, 5000)
    (bagdir / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: ''\n"
                                          "  relative_file_paths:\n  - bag_0.mcap\n")
    for path in (bagdir / "bag_0.mcap", bagdir):
        src = open_source(path)
        assert isinstance(src, McapEventSource)
        np.testing.assert_array_equal(_read_all(src), ev)
    np.testing.assert_array_equal(_read_all(McapEventSource(bagdir)), ev)


# ------------------------------------------------------------------ independent writer (rosbags)

def _time(ros2_store, t_ns):
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return ros2_store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _rosbags_array_bag(ros2_store, path: Path, plugin, msgtype, packets, topic="/dvs/events", extra_topics=()):
    Ty = ros2_store.types
    pkg = msgtype.split("/")[0]
    with Writer(path, version=8, storage_plugin=plugin) as w:
        conn = w.add_connection(topic, msgtype, typestore=ros2_store)
        for mt in extra_topics:
            w.add_connection(f"/extra/{mt.split('/')[0]}", mt, typestore=ros2_store)
        for p in packets:
            evs = [Ty[f"{pkg}/msg/Event"](x=int(e["x"]), y=int(e["y"]), ts=_time(ros2_store, int(e["t"]) * 1000),
                                          polarity=bool(e["p"])) for e in p]
            msg = Ty[msgtype](header=Ty["std_msgs/msg/Header"](stamp=_time(ros2_store, int(p["t"][0]) * 1000),
                                                                frame_id="dvs_camera"),
                              height=H, width=W, events=evs)
            w.write(conn, int(p["t"][-1]) * 1000, ros2_store.serialize_cdr(msg, msgtype))


@pytest.mark.parametrize("plugin", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
@pytest.mark.parametrize("msgtype", ARRAY_TYPES)
def test_rosbags_written_event_arrays_decode_exactly(tmp_path, ros2_store, plugin, msgtype):
    ev = _events(5, 3000, span_us=60_000)
    bag = tmp_path / "bag"
    _rosbags_array_bag(ros2_store, bag, plugin, msgtype, list(rechunk_by_time(ev, 1700)))
    cls = McapEventSource if plugin == StoragePlugin.MCAP else Db3EventSource
    src = open_source(bag)
    assert isinstance(src, cls)
    np.testing.assert_array_equal(_read_all(src), ev)
    storage = next(bag.glob("*.mcap" if plugin == StoragePlugin.MCAP else "*.db3"))
    np.testing.assert_array_equal(_read_all(cls(storage)), ev)


def _codecs():
    return pytest.importorskip("evperiscope.io.codecs", reason="io-formats' codecs not available")


def _rosbags_packet_bag(ros2_store, path: Path, plugin, packets):
    """packets: list of (payload bytes, time_base_ns, stamp_ns, encoding)."""
    Ty = ros2_store.types
    with Writer(path, version=8, storage_plugin=plugin) as w:
        conn = w.add_connection("/event_camera/events", "event_camera_msgs/msg/EventPacket", typestore=ros2_store)
        for seq, (payload, tb, stamp_ns, enc) in enumerate(packets):
            msg = Ty["event_camera_msgs/msg/EventPacket"](
                header=Ty["std_msgs/msg/Header"](stamp=_time(ros2_store, stamp_ns), frame_id="camera"),
                height=H, width=W, seq=seq, time_base=tb, encoding=enc, is_bigendian=False,
                events=np.frombuffer(payload, dtype=np.uint8))
            w.write(conn, stamp_ns + 1000, ros2_store.serialize_cdr(msg, "event_camera_msgs/msg/EventPacket"))


@pytest.mark.parametrize("plugin", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
@pytest.mark.parametrize("encoding,time_base_mode", [("evt3", "zero"), ("evt3", "start"), ("libcaer_cmp", "packet"),
                                                     ("libcaer", "packet"), ("mono", "packet"), ("evt2", "start")])
def test_rosbags_written_event_packets_decode_exactly(tmp_path, ros2_store, plugin, encoding, time_base_mode):
    codecs = _codecs()
    ev = _events(6, 20_000, span_us=200_000)
    packets = []
    for p in rechunk_by_time(ev, 7000):
        if time_base_mode == "zero":  # like the metavision driver: camera clock only, header stamps map it
            tb = 0
        elif time_base_mode == "start":
            tb = int(ev["t"][0]) * 1000
        else:
            tb = int(p["t"][0]) * 1000
        packets.append((codecs.encode(encoding, p, tb), tb, int(p["t"][0]) * 1000, encoding))
    bag = tmp_path / "bag"
    _rosbags_packet_bag(ros2_store, bag, plugin, packets)
    src = open_source(bag)
    got = _read_all(src)
    np.testing.assert_array_equal(got, ev)
    info = open_source(bag).info()
    assert info.encoding == encoding and info.n_events == ev.shape[0] and (info.width, info.height) == (W, H)


def test_our_writer_event_packets(tmp_path):
    codecs = _codecs()
    ev = _events(7, 5000, span_us=50_000)
    p = tmp_path / "pk.mcap"
    with McapWriter(p) as w:
        for pk in rechunk_by_time(ev, 5000):
            tb = int(pk["t"][0]) * 1000
            w.write_event_packet("/event_camera/events", codecs.encode("libcaer_cmp", pk, tb), W, H, "libcaer_cmp",
                                 tb, int(pk["t"][0]))
    np.testing.assert_array_equal(_read_all(McapEventSource(p)), ev)


# ------------------------------------------------------------------ real recordings


def test_real_evt3_db3(real_dir):
    path = real_dir / "ros2_event_camera" / "test_events_1" / "test_events_1.db3"
    info = Db3EventSource(path).info()
    assert (info.n_on, info.n_off, info.n_triggers) == (125_183, 218_291, 2_078)
    assert (info.width, info.height) == (640, 480) and info.encoding == "evt3"
    assert info.topics[0].count == 517 and info.topics[0].msgtype == "event_camera_msgs/msg/EventPacket"
    # the camera clock is mapped onto the header stamps: the events fall inside the bag's 2.08 s
    assert 1_675_956_550_300_000 < info.t_start_us < info.t_end_us < 1_675_956_552_420_000
    assert info.warnings == []
    # the bag directory (metadata.yaml, sqlite3) opens the same way
    assert open_source(path.parent).info().n_events == 125_183 + 218_291


def test_real_libcaer_cmp_mcap(real_dir):
    bagdir = real_dir / "ros2_event_camera" / "test_events_2"
    for path in (bagdir / "test_events_2_0.mcap", bagdir):  # metadata.yaml has an empty storage_identifier
        info = open_source(path).info()
        assert (info.n_on, info.n_off, info.n_triggers) == (211_043, 360_223, 0)
        assert (info.width, info.height) == (346, 260) and info.encoding == "libcaer_cmp"
        assert info.topics[0].count == 100 and info.warnings == []
        # time_base (ns since epoch) + sensor us: inside the bag's ~1 s
        assert 1_744_227_144_700_000 < info.t_start_us < info.t_end_us < 1_744_227_145_800_000


# ------------------------------------------------------------------ bad input


def test_truncated_mcap_yields_prefix_and_warns(tmp_path):
    ev = _events(8, 200_000, span_us=1_000_000)
    full = _write_mcap(tmp_path / "full.mcap", ev, 2000, chunk_size=64 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _read_all(McapEventSource(cut))
    msgs = [str(w.message) for w in caught if issubclass(w.category, DataWarning)]
    assert len(msgs) == 1 and "truncated" in msgs[0] and "bytes unreadable" in msgs[0]
    lost = int(msgs[0].split("MCAP: ")[1].split(" of ")[0])
    # the bytes of the cut file after its last complete record: part of one (~35 kB compressed) chunk
    assert 0 < lost < 64 * 1024 and f"of {len(data) // 2} bytes" in msgs[0]
    assert 0.3 * ev.shape[0] < got.shape[0] < 0.6 * ev.shape[0]
    np.testing.assert_array_equal(got, ev[: got.shape[0]])  # exactly the events before the cut
    info = McapEventSource(cut).info()
    assert info.n_events == got.shape[0] and info.extra["truncated"]["lost_bytes"] == lost
    assert any("truncated" in w for w in info.warnings)
    with pytest.raises(InputError, match="truncated"):
        with McapEventSource(cut, strict=True) as src:
            list(src.chunks())
    # an intact file gives no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        assert _read_all(McapEventSource(full)).shape[0] == ev.shape[0]


@pytest.mark.parametrize("name", ["junk.mcap", "junk.db3", "junk.bin"])
def test_random_bytes_is_one_line_input_error(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(np.random.default_rng(9).integers(0, 256, 5000).astype(np.uint8).tobytes())
    for cls in (McapEventSource, Db3EventSource):
        with pytest.raises(InputError) as exc:
            cls(p).open()
        assert "\n" not in str(exc.value) and p.name in str(exc.value)
    with pytest.raises(InputError):
        open_source(p).open()


def test_sqlite_that_is_not_a_bag(tmp_path):
    import sqlite3

    p = tmp_path / "other.db3"
    con = sqlite3.connect(p)
    con.execute("create table foo (a int)")
    con.commit()
    con.close()
    with pytest.raises(InputError):
        Db3EventSource(p).open()


def test_unknown_type_missing_topic_and_several_topics(tmp_path):
    ev = _events(10, 500)
    p = tmp_path / "m.mcap"
    with McapWriter(p) as w:
        w.write_events("/a/events", ev, W, H)
        w.write_events("/b/events", ev, W, H, msgtype="dvs_msgs/msg/EventArray")
        w.write_pose("/pose", T0, np.eye(4), "world")
    with pytest.raises(InputError, match="several event topics.*/a/events.*/b/events"):
        McapEventSource(p).open()
    with pytest.raises(InputError, match="no topic '/nope'.*available topics: .*/a/events.*/pose"):
        McapEventSource(p, topic="/nope").open()
    with pytest.raises(InputError, match="PoseStamped.*not an event message"):
        McapEventSource(p, topic="/pose").open()
    np.testing.assert_array_equal(_read_all(McapEventSource(p, topic="/b/events")), ev)

    # a bag whose only event-like topic has a type we do not know
    from mcap.writer import Writer as RawWriter

    q = tmp_path / "unknown.mcap"
    with open(q, "wb") as fh:
        rw = RawWriter(fh)
        rw.start(profile="ros2")
        sid = rw.register_schema("foo_msgs/msg/EventArray", "ros2msg", b"uint8[] data\n")
        cid = rw.register_channel("/foo/events", "cdr", sid)
        rw.add_message(cid, 1, b"\x00\x01\x00\x00\x00\x00\x00\x00", 1)
        rw.finish()
    with pytest.raises(InputError, match="no event topic.*foo_msgs/msg/EventArray"):
        McapEventSource(q).open()
    with pytest.raises(InputError, match="foo_msgs/msg/EventArray.*not an event message"):
        McapEventSource(q, topic="/foo/events").open()


def test_events_outside_sensor_dropped_and_counted(tmp_path):
    ev = _events(11, 4000, width=700, height=500)
    p = tmp_path / "oob.mcap"
    with McapWriter(p) as w:
        for pk in rechunk_by_time(ev, 3000):
            w.write_events("/dvs/events", pk, W, H)
    bad = (ev["x"] >= W) | (ev["y"] >= H)
    assert bad.sum() > 100
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _read_all(McapEventSource(p))
    np.testing.assert_array_equal(got, ev[~bad])
    assert any(f"dropped {int(bad.sum())} events outside the sensor" in str(w.message) for w in caught
               if issubclass(w.category, DataWarning))
    info = McapEventSource(p).info()
    assert info.extra["out_of_bounds"] == int(bad.sum()) and info.n_events == int((~bad).sum())


def test_non_monotonic_timestamps_repaired_and_counted(tmp_path):
    ev = _events(12, 6000, span_us=200_000)
    rng = np.random.default_rng(12)
    packets = [pk.copy() for pk in rechunk_by_time(ev, 4000)]
    # shuffle inside each packet (local disorder within the reorder buffer)
    for pk in packets[::3]:
        rng.shuffle(pk)
    # one packet arrives late: written after the next two (its events are < 10 ms old)
    packets[5], packets[6], packets[7] = packets[6], packets[7], packets[5]
    p = tmp_path / "nm.mcap"
    with McapWriter(p) as w:
        for pk in packets:
            w.write_events("/dvs/events", pk, W, H)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with McapEventSource(p, reorder_buffer_us=10_000) as src:
            got = np.concatenate(list(src.chunks()))
            stats = src.stats
    assert np.all(np.diff(got["t"]) >= 0)
    np.testing.assert_array_equal(np.sort(got, order=["t", "x", "y", "p"]), np.sort(ev, order=["t", "x", "y", "p"]))
    assert stats.reordered > 0 and stats.dropped_late == 0
    assert any("out of time order" in str(w.message) for w in caught)
    # events far older than the buffer are dropped and counted, never mis-windowed
    late = ev[:50].copy()
    p2 = tmp_path / "late.mcap"
    with McapWriter(p2) as w:
        for pk in rechunk_by_time(ev, 4000):
            w.write_events("/dvs/events", pk, W, H)
        w.write_events("/dvs/events", late, W, H)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with McapEventSource(p2, reorder_buffer_us=10_000, batch_events=500) as src:
            got2 = np.concatenate(list(src.chunks()))
            assert src.stats.dropped_late == 50
    np.testing.assert_array_equal(got2, ev)
    assert any("dropped 50 events older than the reorder buffer" in str(w.message) for w in caught)


def test_bounded_memory_streaming(tmp_path):
    """Peak memory while streaming is set by chunk / batch sizes, not by the file."""
    n = 2_000_000
    rng = np.random.default_rng(13)
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = T0 + np.arange(n, dtype=np.int64) // 2
    ev["x"] = rng.integers(0, W, n)
    ev["y"] = rng.integers(0, H, n)
    ev["p"] = rng.integers(0, 2, n)
    p = tmp_path / "big.mcap"
    with McapWriter(p, compression="none") as w:
        for k in range(0, n, 1000):
            w.write_events("/dvs/events", ev[k:k + 1000], W, H)
    del ev
    size = p.stat().st_size
    chunk = 50_000  # ~0.8 MB of CDR per chunk; the file is ~40x that
    assert size > 39 * chunk * 16
    total = 0
    with McapEventSource(p, chunk_events=chunk, reorder_buffer_us=2000) as src:
        tracemalloc.start()
        try:
            for c in src.chunks():
                total += c.shape[0]
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    assert total == n
    assert peak < size / 4, f"peak {peak / 1e6:.1f} MB while streaming a {size / 1e6:.1f} MB bag"


@pytest.mark.parametrize("log_follows_events", [True, False])
def test_seek_skips_early_messages_only_when_log_times_follow_events(tmp_path, monkeypatch, log_follows_events):
    from evperiscope.io import cdr

    ev = _events(14, 30_000, span_us=3_000_000)
    p = tmp_path / "long.mcap"
    with McapWriter(p, chunk_size=16 * 1024) as w:
        for i, pk in enumerate(rechunk_by_time(ev, 10_000)):
            data = cdr.encode_event_array(pk, W, H, "dvs", stamp_ns=int(pk["t"][0]) * 1000)
            # a recorder with a foreign clock: log times unrelated to the event stamps
            log_ns = int(pk["t"][0]) * 1000 if log_follows_events else 5_000_000_000 + i
            w.write_raw("/dvs/events", "dv_ros2_msgs/msg/EventArray", data, log_ns)
    calls = []
    real = cdr.decode_event_array_clipped
    monkeypatch.setattr(cdr, "decode_event_array_clipped", lambda *a: calls.append(1) or real(*a))
    a = T0 + 2_500_000
    with McapEventSource(p) as src:
        got = np.concatenate(list(src.chunks(a, None)))
    np.testing.assert_array_equal(got, ev[ev["t"] >= a])
    n_msgs = len(list(rechunk_by_time(ev, 10_000)))
    if log_follows_events:  # only the last ~0.5 s + 1 s margin of 3 s is decoded
        assert len(calls) < 0.6 * n_msgs
    else:
        assert len(calls) == n_msgs


def test_event_packet_out_of_sensor_counted(tmp_path):
    codecs = _codecs()
    ev = _events(15, 3000, width=700, height=500)
    bad = (ev["x"] >= W) | (ev["y"] >= H)
    p = tmp_path / "pk_oob.mcap"
    with McapWriter(p) as w:
        for pk in rechunk_by_time(ev, 5000):
            tb = int(pk["t"][0]) * 1000
            w.write_event_packet("/event_camera/events", codecs.encode("mono", pk, tb), W, H, "mono", tb,
                                 int(pk["t"][0]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _read_all(McapEventSource(p))
    np.testing.assert_array_equal(got, ev[~bad])
    assert any(f"dropped {int(bad.sum())} events outside the sensor" in str(w.message) for w in caught)


def test_cli_info_on_bad_bags(tmp_path, capsys):
    """`evperiscope info`: truncated -> warning + exit 0 (--strict: exit 1); bad input -> one error line."""
    from evperiscope.cli.main import main

    ev = _events(16, 60_000, span_us=600_000)
    full = _write_mcap(tmp_path / "full.mcap", ev, 2000, chunk_size=32 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # main() installs its own filter; keep pytest's quiet
        assert main(["info", str(cut)]) == 0
        out = capsys.readouterr()
        assert "truncated MCAP" in out.err and "dv_ros2_msgs/msg/EventArray" in out.out
        assert main(["info", "--strict", str(cut)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "truncated" in err[0]
        junk = tmp_path / "junk.mcap"
        junk.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
        for argv in (["info", str(junk)], ["info", "--topic", "/nope", str(full)]):
            assert main(argv) == 1
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("evperiscope info: error:"), err


def test_cut_sqlite_bag_is_one_line_error(real_dir, tmp_path):
    data = (real_dir / "ros2_event_camera" / "test_events_1" / "test_events_1.db3").read_bytes()
    p = tmp_path / "cut.db3"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as exc:
        with Db3EventSource(p) as src:
            list(src.chunks())
    assert "\n" not in str(exc.value) and "cut.db3" in str(exc.value)


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_round_trip_other_chunk_compressions(tmp_path, compression):
    ev = _events(17, 20_000)
    p = _write_mcap(tmp_path / f"{compression}.mcap", ev, 3000, compression=compression, chunk_size=50_000)
    np.testing.assert_array_equal(_read_all(McapEventSource(p)), ev)
    with McapEventSource(p) as src:  # the seeking path (chunk index) too
        np.testing.assert_array_equal(np.concatenate(list(src.chunks(T0 + 100_000))), ev[ev["t"] >= T0 + 100_000])
