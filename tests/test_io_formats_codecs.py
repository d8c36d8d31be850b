"""Codecs: EVT 2.0 / 3.0, libcaer_cmp, libcaer, mono — round trips, state, triggers, real payloads."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evperiscope.errors import InputError
from evperiscope.events import EVENT_DTYPE, rechunk_by_time
from evperiscope.io import codecs

from _util import real_path

T0_US = 1_700_000_000_123_456


def _events(n, seed, width=640, height=480, span_us=200_000, t0=T0_US, dense=False):
    rng = np.random.default_rng(seed)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["t"] = t0 + np.sort(rng.integers(0, span_us, n))
    ev["p"] = rng.integers(0, 2, n)
    if dense:  # bursts on one row / column so the vector words get used
        ev["x"] = (rng.integers(0, width // 16, n) * 16 + rng.integers(0, 12, n)) % width
        ev["y"] = rng.integers(0, 4, n) * 7 % height
    else:
        ev["x"] = rng.integers(0, width, n)
        ev["y"] = rng.integers(0, height, n)
    return ev


def _canon(ev):
    """Events in a canonical order (vector words reorder events of one timestamp)."""
    return np.sort(ev, order=["t", "y", "x", "p"])


def _packets_roundtrip(enc, ev, packet_us, width, height, time_base_of):
    st_ = None
    out = []
    for pkt in rechunk_by_time(ev, packet_us):
        tb = time_base_of(pkt)
        buf = codecs.encode(enc, pkt, tb)
        got, st_ = codecs.decode(enc, buf, width, height, st_, tb)
        out.append(got)
    return np.concatenate(out), st_


@pytest.mark.parametrize("enc", ["libcaer_cmp", "libcaer", "mono"])
@pytest.mark.parametrize("dense", [False, True])
def test_eventpacket_roundtrip_with_packet_time_base(enc, dense):
    ev = _events(20_000, seed=3, dense=dense)
    got, st_ = _packets_roundtrip(enc, ev, 1000, 640, 480, lambda p: int(p["t"][0]) * 1000 - 777_000)
    assert got.shape == ev.shape
    np.testing.assert_array_equal(_canon(got), _canon(ev))
    assert st_.n_out_of_bounds == 0 and st_.n_triggers == 0


@pytest.mark.parametrize("dense", [False, True])
def test_evt3_roundtrip_state_carries_across_packets_and_rollover(dense):
    # 40 s of events: the 24-bit (16.7 s) counter rolls over twice inside the stream
    ev = _events(30_000, seed=4, span_us=40_000_000, t0=0, dense=dense)
    got, st_ = _packets_roundtrip("evt3", ev, 3000, 640, 480, lambda p: 0)
    np.testing.assert_array_equal(_canon(got), _canon(ev))
    assert st_.has_valid_time


def test_evt3_constant_time_base_restores_epoch_times():
    ev = _events(5000, seed=5)
    base_us = (T0_US >> 24) << 24  # a multiple of the 24-bit period
    got, _ = _packets_roundtrip("evt3", ev, 2000, 640, 480, lambda p: base_us * 1000)
    np.testing.assert_array_equal(_canon(got), _canon(ev))


def test_evt3_vector_words_are_used_and_decoded():
    ev = np.zeros(12, dtype=EVENT_DTYPE)
    ev["x"] = np.arange(100, 112)
    ev["y"] = 5
    ev["t"] = 1234
    ev["p"] = 1
    buf = codecs.encode_evt3(ev)
    w = np.frombuffer(buf, "<u2")
    codes = w >> 12
    assert (codes == 0x3).sum() == 1 and (codes == 0x4).sum() == 1  # VECT_BASE_X + VECT_12
    got, _ = codecs.decode_evt3(buf, 640, 480)
    np.testing.assert_array_equal(got, ev)


def test_evt2_roundtrip_chunked_words():
    ev = _events(20_000, seed=6, t0=10_000_000)
    buf = codecs.encode_evt2(ev)
    st_ = None
    out = []
    # any split on a 4-byte boundary decodes the same stream
    for i in range(0, len(buf), 4 * 997):
        got, st_ = codecs.decode_evt2(buf[i:i + 4 * 997], 640, 480, st_)
        out.append(got)
    np.testing.assert_array_equal(np.concatenate(out), ev)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 400), st.sampled_from(["evt3", "evt2", "libcaer_cmp", "libcaer", "mono"]))
def test_roundtrip_property(seed, n, enc):
    ev = _events(n, seed=seed, width=346, height=260, span_us=3_000_000, t0=5_000_000)
    tb = 0 if enc in ("evt3", "evt2") else 4_000_000_000
    got, _ = codecs.decode(enc, codecs.encode(enc, ev, tb), 346, 260, None, tb)
    np.testing.assert_array_equal(_canon(got), _canon(ev))


@pytest.mark.parametrize("enc", ["evt3", "evt2", "libcaer_cmp", "libcaer", "mono"])
def test_out_of_sensor_events_dropped_and_counted(enc):
    ev = _events(2000, seed=7, t0=2_000_000, span_us=100_000)
    tb = 0 if enc in ("evt3", "evt2") else 1_000_000_000
    buf = codecs.encode(enc, ev, tb)
    got, st_ = codecs.decode(enc, buf, 320, 240, None, tb)
    inside = (ev["x"] < 320) & (ev["y"] < 240)
    assert st_.n_out_of_bounds == int((~inside).sum()) > 0
    np.testing.assert_array_equal(_canon(got), _canon(ev[inside]))


def test_evt3_triggers_counted_not_yielded():
    # TIME_HIGH 1, TIME_LOW 2, ADDR_Y 7, ADDR_X 9 (ON), trigger rising id 3, TIME_LOW 5, trigger falling, ADDR_X 10 (OFF)
    words = np.array([0x8001, 0x6002, 0x0007, 0x2000 | 0x800 | 9, 0xA301, 0x6005, 0xA300, 0x2000 | 10], "<u2")
    ev, st_ = codecs.decode_evt3(words.tobytes(), 640, 480)
    assert ev.shape[0] == 2
    assert ev["t"].tolist() == [(1 << 12) | 2, (1 << 12) | 5]
    assert ev["p"].tolist() == [1, 0] and ev["x"].tolist() == [9, 10] and ev["y"].tolist() == [7, 7]
    assert st_.n_trigger_edges == 2 and st_.n_trigger_rising == 1 and st_.n_triggers == 1
    assert st_.triggers["t"].tolist() == [(1 << 12) | 2, (1 << 12) | 5]
    assert st_.triggers["id"].tolist() == [3, 3] and st_.triggers["value"].tolist() == [1, 0]


def test_evt2_triggers_and_events_before_first_time_high():
    cd = lambda p, ts, x, y: (p << 28) | (ts << 22) | (x << 11) | y  # noqa: E731
    words = np.array([cd(1, 1, 5, 5),              # before any TIME_HIGH: no usable time, skipped
                      (0x8 << 28) | 3,             # TIME_HIGH 3 -> t = 3 << 6
                      cd(1, 4, 10, 20), (0xA << 28) | (7 << 22) | (2 << 8) | 1, cd(0, 9, 11, 21)], "<u4")
    ev, st_ = codecs.decode_evt2(words.tobytes(), 640, 480)
    assert ev["t"].tolist() == [(3 << 6) | 4, (3 << 6) | 9]
    assert ev["x"].tolist() == [10, 11] and ev["p"].tolist() == [1, 0]
    assert st_.n_trigger_edges == 1 and st_.triggers["t"].tolist() == [(3 << 6) | 7]


def test_time_base_units_are_nanoseconds():
    ev = np.zeros(1, dtype=EVENT_DTYPE)
    ev["t"] = 1_000_000_123  # us
    for enc in ("libcaer_cmp", "libcaer", "mono"):
        buf = codecs.encode(enc, ev, 1_000_000_000_000)  # time base 1e12 ns = 1e9 us
        got, _ = codecs.decode(enc, buf, 640, 480, None, 1_000_000_000_000)
        assert int(got["t"][0]) == 1_000_000_123, enc
    # mono keeps nanoseconds inside the packet: 1500 ns -> 1 us after the base
    w = np.array([1500 | (3 << 32) | (4 << 48) | (1 << 63)], "<u8")
    got, _ = codecs.decode_mono(w.tobytes(), 640, 480, None, 2_000_000)
    assert got.tolist() == [(3, 4, 2001, 1)]


def test_bad_use_raises_input_errors():
    with pytest.raises(InputError):
        codecs.get_decoder("evt4")
    ev = _events(10, seed=1)
    with pytest.raises(InputError):
        codecs.encode_evt3(ev[::-1])  # unsorted
    with pytest.raises(InputError):
        codecs.encode_mono(ev, int(ev["t"][0]) * 1000 + 10**12)  # events before the time base
    st_ = codecs.CodecState(encoding="evt3")
    with pytest.raises(InputError):
        codecs.decode_mono(b"", 640, 480, st_)


def test_random_bytes_decode_without_crashing():
    rng = np.random.default_rng(11)
    buf = rng.integers(0, 256, 100_003, dtype=np.uint8).tobytes()
    for enc in codecs.DECODERS:
        ev, st_ = codecs.decode(enc, buf, 640, 480)
        assert ev.dtype == EVENT_DTYPE
        assert np.all(ev["x"] < 640) and np.all(ev["y"] < 480)


# ------------------------------------------------------------------ real payloads (read with rosbags / mcap directly)

def _decode_all(msgs):
    st_ = None
    out = []
    tsum = 0
    for m in msgs:
        ev, st_ = codecs.decode(m.encoding, m.events, m.width, m.height, st_, m.time_base)
        out.append(ev)
        tsum += int(ev["t"].sum()) + int(st_.triggers["t"].sum())
    return np.concatenate(out), st_, tsum


def test_real_evt3_db3_counts_and_reference_time_sum(ros2_store):
    import sqlite3

    p = real_path("ros2_event_camera/test_events_1/test_events_1.db3")
    ts = ros2_store
    con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
    rows = con.execute("select data from messages order by timestamp").fetchall()
    con.close()
    msgs = [ts.deserialize_cdr(r[0], "event_camera_msgs/msg/EventPacket") for r in rows]
    assert len(msgs) == 517 and msgs[0].encoding == "evt3" and msgs[0].time_base == 0
    ev, st_, tsum = _decode_all(msgs)
    assert int((ev["p"] == 1).sum()) == 125_183
    assert int((ev["p"] == 0).sum()) == 218_291
    assert st_.n_triggers == 2_078  # completed pulses (falling edges); 2,079 rising edges
    assert st_.n_trigger_edges == 4_157
    # camera clock: first sensor time and the sum of all event + trigger times of event_camera_py's tests
    assert int(ev["t"][0]) == 7_139_845
    assert tsum == 2_885_601_049_874
    assert np.all(np.diff(ev["t"]) >= 0)


def test_real_libcaer_cmp_mcap_counts_and_epoch_times(ros2_store):
    from mcap.reader import make_reader

    p = real_path("ros2_event_camera/test_events_2/test_events_2_0.mcap")
    ts = ros2_store
    with open(p, "rb") as fh:
        msgs = [ts.deserialize_cdr(m.data, "event_camera_msgs/msg/EventPacket")
                for _, _, m in make_reader(fh).iter_messages()]
    assert len(msgs) == 100 and msgs[0].encoding == "libcaer_cmp"
    ev, st_, _ = _decode_all(msgs)
    assert int((ev["p"] == 1).sum()) == 211_043
    assert int((ev["p"] == 0).sum()) == 360_223
    assert st_.n_out_of_bounds == 0
    # time_base is epoch nanoseconds; events start at the first packet's base
    assert int(ev["t"][0]) == msgs[0].time_base // 1000
    assert np.all(np.diff(ev["t"]) >= 0)


def test_real_payloads_reencode_exactly(ros2_store):
    """Our encoders reproduce real streams: decode a real bag, re-encode per packet, decode again."""
    from mcap.reader import make_reader

    p = real_path("ros2_event_camera/test_events_2/test_events_2_0.mcap")
    ts = ros2_store
    with open(p, "rb") as fh:
        msgs = [ts.deserialize_cdr(m.data, "event_camera_msgs/msg/EventPacket")
                for _, _, m in make_reader(fh).iter_messages()][:30]
    st_a = st_b = None
    base_ns = (msgs[0].time_base // 1000 >> 24 << 24) * 1000  # one constant evt3 time base (multiple of 2^24 us)
    for m in msgs:
        ev, st_a = codecs.decode_libcaer_cmp(m.events, m.width, m.height, st_a, m.time_base)
        for enc in ("libcaer_cmp", "libcaer", "mono"):
            buf = codecs.encode(enc, ev, m.time_base)
            back, _ = codecs.decode(enc, buf, m.width, m.height, None, m.time_base)
            np.testing.assert_array_equal(back, ev)
        buf = codecs.encode_evt3(ev, base_ns)
        back, st_b = codecs.decode_evt3(buf, m.width, m.height, st_b, base_ns)
        np.testing.assert_array_equal(back, ev)
