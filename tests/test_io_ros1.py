"""ROS 1 bags (.bag): the real evt3 EventPacket bag against its ROS 2 twin, written dvs_msgs bags, bad input, CLI."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer

from evperiscope.cli.main import main
from evperiscope.errors import DataWarning, InputError
from evperiscope.events import EVENT_DTYPE, rechunk_by_time
from evperiscope.io.base import open_source
from evperiscope.io.ros1 import RosbagEventSource, decode_event_array, parse_event_packet
from evperiscope.io.ros2 import McapEventSource, McapWriter

from _util import ROS1_EVENT_MSG, random_events, real_path, ros1_typestore

REAL_BAG = "ros2_event_camera/test_events_1_ros1.bag"
REAL_DB3 = "ros2_event_camera/test_events_1/test_events_1.db3"
W, H = 640, 480


def _array_msg(store, pkg: str, ev: np.ndarray, seq: int = 0):
    """A rosbags EventArray object of ``ev`` (stamp = first event)."""
    T = store.types
    Time = T["builtin_interfaces/msg/Time"]
    Ev = T[f"{pkg}/msg/Event"]

    def tm(t_us: int):
        return Time(sec=int(t_us) // 1_000_000, nanosec=(int(t_us) % 1_000_000) * 1000)
    more = {"extra": 0} if "extra" in Ev.__dataclass_fields__ else {}  # the odd definition of one test
    events = [Ev(x=int(e["x"]), y=int(e["y"]), ts=tm(e["t"]), polarity=bool(e["p"]), **more) for e in ev]
    hdr = T["std_msgs/msg/Header"](seq=seq, stamp=tm(ev["t"][0]), frame_id="dvs")
    return T[f"{pkg}/msg/EventArray"](header=hdr, height=H, width=W, events=events)


def _write_bag(path: Path, packets: list[np.ndarray], pkg: str = "dvs_msgs", topic: str = "/dvs/events",
               store=None, extra=None, compression: str | None = None) -> Path:
    """A ROS 1 bag of EventArray messages written by rosbags, in the given order (record time = arrival)."""
    store = store or ros1_typestore(pkg)
    w = Writer(path)
    if compression:
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    w.chunk_threshold = 64 * 1024
    with w:
        conn = w.add_connection(topic, f"{pkg}/msg/EventArray", typestore=store)
        if extra is not None:
            extra(w, store)
        t_rec = 0
        for k, pk in enumerate(packets):
            msg = _array_msg(store, pkg, pk, k)
            t_rec = max(t_rec + 1, int(pk["t"].max()) * 1000)  # arrival: after its last event, never backwards
            w.write(conn, t_rec, store.serialize_ros1(msg, f"{pkg}/msg/EventArray"))
    return path


def _read_all(src) -> np.ndarray:
    with src:
        chunks = list(src.chunks())
    return np.concatenate(chunks) if chunks else np.empty(0, EVENT_DTYPE)


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> tuple[Path, np.ndarray]:
    ev = random_events(6000, seed=1, span_us=300_000)
    path = tmp_path_factory.mktemp("ros1") / "small.bag"
    return _write_bag(path, list(rechunk_by_time(ev, 5000))), ev


# ------------------------------------------------------------------ the real bag


def test_real_evt3_bag_equals_its_ros2_twin():
    bag, db3 = real_path(REAL_BAG), real_path(REAL_DB3)
    with open_source(bag) as src:
        assert isinstance(src, RosbagEventSource)
        info = src.info()
        got = np.concatenate(list(src.chunks()))
    assert (info.n_on, info.n_off, info.n_triggers) == (125_183, 218_291, 2_078)
    assert (info.width, info.height, info.encoding, info.format) == (640, 480, "evt3", "rosbag1")
    assert [(t.name, t.msgtype, t.count) for t in info.topics] == \
        [("/event_camera/events", "event_camera_msgs/msg/EventPacket", 517)]
    assert info.warnings == [] and info.extra["event_messages"] == 517
    with open_source(db3) as src:
        ref_info = src.info()
        ref = np.concatenate(list(src.chunks()))
    assert (info.t_start_us, info.t_end_us) == (ref_info.t_start_us, ref_info.t_end_us)
    np.testing.assert_array_equal(got, ref)  # the same events, times included, in the same order


def test_real_bag_quick_info_from_the_index():
    bag = real_path(REAL_BAG)
    with open_source(bag) as src:
        quick = src.quick_info()
        full = RosbagEventSource(bag).info()
    assert not quick.exact and quick.extra["event_messages"] == 517 and "bag index" in quick.extra["quick"]["n_events"]
    assert (quick.t_start_us, quick.t_end_us) == (full.t_start_us, full.t_end_us)
    assert 0.6 * full.n_events < quick.n_events < 1.4 * full.n_events
    assert (quick.width, quick.height, quick.encoding) == (640, 480, "evt3")


def test_real_bag_packet_framing_equals_rosbags():
    from rosbags.highlevel import AnyReader

    with AnyReader([real_path(REAL_BAG)]) as r:
        for k, (conn, _, raw) in enumerate(r.messages()):
            ref = r.deserialize(raw, conn.msgtype)
            pkt = parse_event_packet(raw)
            assert (pkt.width, pkt.height, pkt.seq, pkt.time_base, pkt.encoding, pkt.is_bigendian) == \
                (ref.width, ref.height, ref.seq, ref.time_base, ref.encoding, ref.is_bigendian)
            assert pkt.header.stamp_ns == ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec
            assert bytes(pkt.events) == bytes(ref.events)
            if k == 5:
                break


# ------------------------------------------------------------------ written dvs_msgs / prophesee bags


@pytest.mark.parametrize("pkg", ["dvs_msgs", "prophesee_event_msgs"])
def test_written_event_arrays_round_trip(tmp_path, pkg):
    ev = random_events(3000, seed=2, span_us=200_000)
    path = _write_bag(tmp_path / "ev.bag", list(rechunk_by_time(ev, 4000)), pkg=pkg, compression="lz4")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        got = _read_all(open_source(path))
    np.testing.assert_array_equal(got, ev)
    info = RosbagEventSource(path).info()
    assert info.n_events == ev.shape[0] and info.n_on == int((ev["p"] > 0).sum())
    assert (info.t_start_us, info.t_end_us) == (int(ev["t"][0]), int(ev["t"][-1]) + 1)
    assert info.encoding == f"{pkg}/msg/EventArray" and (info.width, info.height) == (W, H)


def test_vectorized_decoder_equals_rosbags_deserializer(small_bag):
    from rosbags.highlevel import AnyReader

    path, _ = small_bag
    with AnyReader([path]) as r:
        for k, (conn, _, raw) in enumerate(r.messages()):
            ref = r.deserialize(raw, conn.msgtype)
            got = decode_event_array(raw)
            assert got.shape[0] == len(ref.events) > 0
            np.testing.assert_array_equal(got["x"], [e.x for e in ref.events])
            np.testing.assert_array_equal(got["y"], [e.y for e in ref.events])
            np.testing.assert_array_equal(got["t"], [e.ts.sec * 1_000_000 + e.ts.nanosec // 1000 for e in ref.events])
            np.testing.assert_array_equal(got["p"], [int(e.polarity) for e in ref.events])
            if k == 4:
                break


def test_time_range_chunks_and_quick_info(small_bag):
    path, ev = small_bag
    t0, t1 = int(ev["t"][1000]), int(ev["t"][4000])
    with RosbagEventSource(path, chunk_events=700) as src:
        parts = list(src.chunks(t0, t1))
        quick = src.quick_info()
    assert max(p.shape[0] for p in parts) <= 700
    np.testing.assert_array_equal(np.concatenate(parts), ev[(ev["t"] >= t0) & (ev["t"] < t1)])
    assert (quick.t_start_us, quick.t_end_us) == (int(ev["t"][0]), int(ev["t"][-1]) + 1)
    assert 0.8 * ev.shape[0] < quick.n_events < 1.2 * ev.shape[0] and not quick.exact


def test_out_of_order_packets_repaired_like_the_ros2_reader(tmp_path):
    ev = random_events(6000, seed=12, span_us=200_000)
    rng = np.random.default_rng(12)
    packets = [pk.copy() for pk in rechunk_by_time(ev, 4000)]
    for pk in packets[::3]:
        rng.shuffle(pk)  # disorder inside a packet
    packets[5], packets[6], packets[7] = packets[6], packets[7], packets[5]  # one packet late (< 10 ms)
    packets.append(ev[:50].copy())  # far older than the reorder buffer: dropped and counted
    bag = _write_bag(tmp_path / "nm.bag", packets)
    mcap = tmp_path / "nm.mcap"
    with McapWriter(mcap) as w:
        for pk in packets:
            w.write_events("/dvs/events", pk, W, H, msgtype="dvs_msgs/msg/EventArray")
    results = []
    for src in (RosbagEventSource(bag, batch_events=500), McapEventSource(mcap, batch_events=500)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with src:
                got = np.concatenate(list(src.chunks()))
                stats = (src.stats.reordered, src.stats.dropped_late)
        results.append((got, stats, sorted(str(w.message).split(": ", 1)[1] for w in caught
                                           if issubclass(w.category, DataWarning))))
    (got, stats, msgs), (ref, ref_stats, ref_msgs) = results
    np.testing.assert_array_equal(got, ref)
    order = ["t", "x", "y", "p"]  # shuffled events with equal times may come back in any order
    np.testing.assert_array_equal(np.sort(got, order=order), np.sort(ev, order=order))
    assert stats == ref_stats and stats[0] > 0 and stats[1] == 50 and msgs == ref_msgs


def test_events_outside_sensor_dropped_and_counted(tmp_path):
    ev = random_events(2000, seed=3, span_us=100_000)
    ev["x"][::100] = W + 5
    path = _write_bag(tmp_path / "oob.bag", list(rechunk_by_time(ev, 5000)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _read_all(RosbagEventSource(path))
    np.testing.assert_array_equal(got, ev[ev["x"] < W])
    assert any("dropped 20 events outside the sensor" in str(w.message) for w in caught)


def test_camera_info_topic(tmp_path):
    from evperiscope.camera import default_camera

    cam = default_camera()

    def add_info(w, store):
        T = store.types
        conn = w.add_connection("/dvs/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store)
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        hdr = T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="dvs")
        P = np.zeros((3, 4))
        P[:, :3] = cam.K
        msg = T["sensor_msgs/msg/CameraInfo"](header=hdr, height=cam.height, width=cam.width,
                                              distortion_model="plumb_bob", D=np.asarray(cam.D, float),
                                              K=cam.K.reshape(9).astype(float), R=np.eye(3).reshape(9),
                                              P=P.reshape(12), binning_x=0, binning_y=0, roi=roi)
        w.write(conn, 10**9, store.serialize_ros1(msg, "sensor_msgs/msg/CameraInfo"))

    path = _write_bag(tmp_path / "cal.bag", list(rechunk_by_time(random_events(500, seed=4), 50_000)),
                      extra=add_info)
    with RosbagEventSource(path) as src:
        got = src.camera_info()
        assert src.topic == "/dvs/events"  # a CameraInfo topic is not an event topic
    assert got is not None and (got.width, got.height) == (cam.width, cam.height)
    np.testing.assert_allclose(got.K, cam.K)
    with RosbagEventSource(real_path(REAL_BAG)) as src:
        assert src.camera_info() is None


# ------------------------------------------------------------------ bad input


def test_truncated_bag_yields_prefix_and_warns(tmp_path):
    ev = random_events(40_000, seed=8, span_us=1_000_000)
    full = _write_bag(tmp_path / "full.bag", list(rechunk_by_time(ev, 5000)))
    data = full.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _read_all(open_source(cut))
    msgs = [str(w.message) for w in caught if issubclass(w.category, DataWarning)]
    assert len(msgs) == 1 and "truncated" in msgs[0] and f"of {len(data) // 2} bytes unreadable" in msgs[0]
    assert 0.3 * ev.shape[0] < got.shape[0] < 0.6 * ev.shape[0]
    np.testing.assert_array_equal(got, ev[: got.shape[0]])  # exactly the events before the cut
    info = RosbagEventSource(cut).info()
    assert info.n_events == got.shape[0] and info.extra["truncated"]["lost_bytes"] > 0
    assert any("truncated" in w for w in info.warnings)
    assert RosbagEventSource(cut).quick_info().n_events == got.shape[0]  # no index: the scan
    with pytest.raises(InputError, match="truncated"):
        RosbagEventSource(cut, strict=True).open()
    # a recorder's unindexed .bag.active opens by its magic
    active = tmp_path / "rec.bag.active"
    active.write_bytes(data[: len(data) // 2])
    assert open_source(active).info().n_events == got.shape[0]
    # cut inside the first chunk: nothing readable, one clear line
    tiny = tmp_path / "tiny.bag"
    tiny.write_bytes(data[:6000])
    with pytest.raises(InputError) as exc:
        RosbagEventSource(tiny).open()
    assert "\n" not in str(exc.value) and "tiny.bag" in str(exc.value)


def test_bad_files_topics_and_definitions_are_one_line_errors(tmp_path, small_bag):
    path, _ = small_bag
    junk = tmp_path / "junk.bag"
    junk.write_bytes(np.random.default_rng(9).integers(0, 256, 5000).astype(np.uint8).tobytes())
    old = tmp_path / "old.bag"
    old.write_bytes(b"#ROSBAG V1.2\n" + bytes(200))
    cases = [(RosbagEventSource(junk), "not a ROS 1 bag"), (RosbagEventSource(old), "version"),
             (RosbagEventSource(path, topic="/nope"), "no topic '/nope'; available topics: /dvs/events")]
    # a bag without an event topic
    store = ros1_typestore()
    plain = tmp_path / "plain.bag"
    with Writer(plain) as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(conn, 1, store.serialize_ros1(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    cases.append((RosbagEventSource(plain), "no event topic"))
    cases.append((RosbagEventSource(plain, topic="/chatter"), "not an event message"))
    # two event topics: --topic needed
    two = _write_bag(tmp_path / "two.bag", list(rechunk_by_time(random_events(300, seed=5), 50_000)),
                     extra=lambda w, s: w.add_connection("/cam2/events", "dvs_msgs/msg/EventArray", typestore=s))
    cases.append((RosbagEventSource(two), "several event topics, choose one with --topic"))
    # an Event definition whose layout we do not know (an extra field)
    odd = _write_bag(tmp_path / "odd.bag", list(rechunk_by_time(random_events(300, seed=6), 50_000)),
                     store=ros1_typestore(event_msg=ROS1_EVENT_MSG + "uint8 extra\n"))
    cases.append((RosbagEventSource(odd), "differs from the known layout"))
    for src, text in cases:
        with pytest.raises(InputError) as exc:
            src.open()
        assert text in str(exc.value) and "\n" not in str(exc.value), str(exc.value)
    assert RosbagEventSource(two, topic="/dvs/events").info().n_events == 300


# ------------------------------------------------------------------ command line


def test_cli_info_and_run_on_the_real_bag(capsys):
    bag = real_path(REAL_BAG)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["info", str(bag)]) == 0
        out = capsys.readouterr().out
        assert all(s in out for s in ("rosbag1 (evt3)", "125,183", "218,291", "2,078", "640 x 480",
                                      "/event_camera/events", "messages"))
        assert main(["info", "--quick", str(bag)]) == 0
        assert "about" in capsys.readouterr().out
        rc = main(["run", str(bag), "--detect-only", "--rotors", "2", "--no-progress"])
        out, err = capsys.readouterr()
    assert rc == 0, err
    assert "Traceback" not in err and "rosbag1, 517 event messages" in err and "343474 events" in err
