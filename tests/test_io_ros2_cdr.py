"""Vectorized CDR of event messages against rosbags' own serializer (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest

from evperiscope.errors import InputError
from evperiscope.events import make_events
from evperiscope.io import cdr

from _util import ROS2_EVENT_PKGS

PKGS = list(ROS2_EVENT_PKGS)


def _random_events(rng, n):
    t = np.sort(rng.integers(1_700_000_000_000_000, 1_700_000_030_000_000, n))
    return make_events(rng.integers(0, 65535, n), rng.integers(0, 65535, n), t, rng.integers(0, 2, n))


def _rosbags_array(ros2_store, pkg, ev, width, height, frame_id, stamp_ns):
    Ty = ros2_store.types
    Time, Event = Ty["builtin_interfaces/msg/Time"], Ty[f"{pkg}/msg/Event"]
    evs = [Event(x=int(e["x"]), y=int(e["y"]),
                 ts=Time(sec=int(e["t"]) // 1_000_000, nanosec=int(e["t"]) % 1_000_000 * 1000),
                 polarity=bool(e["p"])) for e in ev]
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    msg = Ty[f"{pkg}/msg/EventArray"](
        header=Ty["std_msgs/msg/Header"](stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id),
        height=height, width=width, events=evs)
    return bytes(ros2_store.serialize_cdr(msg, f"{pkg}/msg/EventArray")), msg


@pytest.mark.parametrize("pkg", PKGS)
@pytest.mark.parametrize("n", [0, 1, 2, 7, 33])
@pytest.mark.parametrize("frame_id", ["", "a", "dv", "dvs", "cam0", "event_camera_optical"])
def test_event_array_bytes_identical_to_rosbags(ros2_store, pkg, n, frame_id):
    rng = np.random.default_rng(n * 31 + len(frame_id))
    ev = _random_events(rng, n)
    stamp_ns = 1_700_000_000_123_456_789
    ref, _ = _rosbags_array(ros2_store, pkg, ev, 640, 480, frame_id, stamp_ns)
    mine = cdr.encode_event_array(ev, 640, 480, frame_id, stamp_ns=stamp_ns)
    assert mine == ref
    for engine in ("numba", "numpy"):
        got, w, h, header = cdr.decode_event_array(ref, engine=engine)
        assert (w, h) == (640, 480)
        assert header.frame_id == frame_id and header.stamp_ns == stamp_ns
        np.testing.assert_array_equal(got, ev)
    # decoding into a larger preallocated buffer fills only its head
    buf = np.zeros(n + 3, dtype=ev.dtype)
    got, _, _, _ = cdr.decode_event_array(ref, out=buf)
    np.testing.assert_array_equal(buf[:n], ev)
    assert not buf["t"][n:].any() and not buf["x"][n:].any() and cdr.event_array_count(ref) == n


def test_decode_matches_rosbags_deserializer_sub_microsecond(ros2_store):
    """Nanoseconds below 1 us are floored, like every reader of microsecond event time."""
    Ty = ros2_store.types
    Time, Event = Ty["builtin_interfaces/msg/Time"], Ty["dvs_msgs/msg/Event"]
    nsecs = [0, 999, 1000, 1999, 999_999_999]
    evs = [Event(x=i, y=2 * i, ts=Time(sec=100 + i, nanosec=ns), polarity=i % 2 == 0) for i, ns in enumerate(nsecs)]
    msg = Ty["dvs_msgs/msg/EventArray"](header=Ty["std_msgs/msg/Header"](stamp=Time(sec=1, nanosec=0), frame_id="x"),
                                        height=10, width=20, events=evs)
    data = bytes(ros2_store.serialize_cdr(msg, "dvs_msgs/msg/EventArray"))
    for engine in ("numba", "numpy"):
        got, w, h, _ = cdr.decode_event_array(data, engine=engine)
        assert (w, h) == (20, 10)
        assert got["t"].tolist() == [(100 + i) * 1_000_000 + ns // 1000 for i, ns in enumerate(nsecs)]
        assert got["x"].tolist() == [0, 1, 2, 3, 4] and got["y"].tolist() == [0, 2, 4, 6, 8]
        assert got["p"].tolist() == [1, 0, 1, 0, 1]


def test_negative_and_extreme_times_round_trip():
    rng = np.random.default_rng(2)
    t = np.array([-(2**31) * 1_000_000, -1, 0, 1, 999_999, (2**31 - 1) * 1_000_000 + 999_999], dtype=np.int64)
    ev = make_events(rng.integers(0, 65536, t.size), rng.integers(0, 65536, t.size), t, rng.integers(0, 2, t.size))
    data = cdr.encode_event_array(ev, 1, 1)
    for engine in ("numba", "numpy"):
        np.testing.assert_array_equal(cdr.decode_event_array(data, engine=engine)[0], ev)
    with pytest.raises(InputError, match="int32 seconds"):
        cdr.encode_event_array(make_events([0], [0], [2**31 * 1_000_000]), 1, 1)


def test_truncated_event_array_is_input_error(ros2_store):
    ev = _random_events(np.random.default_rng(1), 10)
    data = cdr.encode_event_array(ev, 640, 480)
    with pytest.raises(InputError):
        cdr.decode_event_array(data[:-5])
    with pytest.raises(InputError):
        cdr.decode_event_array(b"\x00\x00\x00\x00" + data[4:])  # big-endian encapsulation


@pytest.mark.parametrize("frame_id", ["", "cam", "camera", "0293"])
@pytest.mark.parametrize("encoding", ["evt3", "libcaer_cmp", "mono"])
@pytest.mark.parametrize("n_bytes", [0, 1, 6, 64])
def test_event_packet_matches_rosbags(ros2_store, frame_id, encoding, n_bytes):
    rng = np.random.default_rng(n_bytes)
    payload = rng.integers(0, 256, n_bytes).astype(np.uint8)
    Ty = ros2_store.types
    Time = Ty["builtin_interfaces/msg/Time"]
    msg = Ty["event_camera_msgs/msg/EventPacket"](
        header=Ty["std_msgs/msg/Header"](stamp=Time(sec=1675956550, nanosec=318916461), frame_id=frame_id),
        height=480, width=640, seq=5590, time_base=1744227144732712000, encoding=encoding, is_bigendian=False,
        events=payload)
    ref = bytes(ros2_store.serialize_cdr(msg, "event_camera_msgs/msg/EventPacket"))
    mine = cdr.encode_event_packet(payload, 640, 480, encoding, time_base=1744227144732712000, seq=5590,
                                   stamp_ns=1675956550318916461, frame_id=frame_id)
    assert mine == ref
    pkt = cdr.parse_event_packet(ref)
    assert (pkt.width, pkt.height, pkt.seq, pkt.time_base) == (640, 480, 5590, 1744227144732712000)
    assert pkt.encoding == encoding and pkt.header.frame_id == frame_id and not pkt.is_bigendian
    assert pkt.header.stamp_ns == 1675956550318916461
    assert bytes(pkt.events) == payload.tobytes()


def test_times_range_without_decoding():
    ev = _random_events(np.random.default_rng(3), 9)
    data = cdr.encode_event_array(ev, 640, 480)
    assert cdr.event_array_times_range(data) == (int(ev["t"][0]), int(ev["t"][-1]))
    assert cdr.event_array_times_range(cdr.encode_event_array(ev[:1], 640, 480)) == (int(ev["t"][0]),) * 2
    assert cdr.event_array_times_range(cdr.encode_event_array(ev[:0], 640, 480)) is None
