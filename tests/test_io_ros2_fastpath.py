"""The fast EventArray path of the ROS 2 reader against the reference decode.

The reference is the plain per-message decode (numpy engine), then
``clip_to_sensor`` and ``events.reorder``; the fast path decodes and clips in
one compiled pass, skips the reorder copies while the stream is in order,
reads in a background thread and caches ``info()``.
"""

from __future__ import annotations

import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evperiscope.errors import InputError
from evperiscope.events import EVENT_DTYPE, StreamStats, clip_to_sensor, make_events, reorder
from evperiscope.io import cdr
from evperiscope.io._stream import prefetch, reorder_flagged
from evperiscope.io.ros2 import McapEventSource, McapWriter

T0 = 1_700_000_000_000_000
W, H = 640, 480


def _reference(path: Path, width: int, height: int, buffer_us: int = 10_000) -> tuple[np.ndarray, StreamStats]:
    """Every message decoded on its own (numpy engine), clipped, through events.reorder."""
    from evperiscope.io.ros2 import Bag

    stats = StreamStats()

    def decoded():
        with Bag(path) as bag:
            for _, _, _, data in bag.messages({"/dvs/events"}):
                ev = cdr.decode_event_array(data, engine="numpy")[0].copy()
                yield clip_to_sensor(ev, width, height, stats)

    out = list(reorder(decoded(), buffer_us, stats))
    return (np.concatenate(out) if out else np.empty(0, EVENT_DTYPE)), stats


def _read(path: Path, **kw) -> tuple[np.ndarray, StreamStats]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with McapEventSource(path, **kw) as src:
            chunks = list(src.chunks())
            stats = src.stats
    return (np.concatenate(chunks) if chunks else np.empty(0, EVENT_DTYPE)), stats


def _odd_packets(ev: np.ndarray, rng) -> list[np.ndarray]:
    """Packets of 0, 1, 2, 3 ... thousands of events (every CDR tail layout), in file order."""
    out, k = [], 0
    while k < ev.shape[0]:
        n = int(rng.choice([0, 1, 2, 3, 5, 17, 255, 4096]))
        out.append(ev[k:k + n])
        k += n
    return out


def _write(path: Path, packets, rng, width: int = W, height: int = H) -> Path:
    with McapWriter(path, chunk_size=64 * 1024) as w:
        for pk in packets:
            fid = "dvs"[: int(rng.integers(0, 4))] + "x" * int(rng.integers(0, 6))  # every string padding
            stamp = int(pk["t"][0]) if pk.shape[0] else T0
            w.write_raw("/dvs/events", "dv_ros2_msgs/msg/EventArray",
                        cdr.encode_event_array(pk, width, height, fid, stamp_ns=stamp * 1000), stamp * 1000)
    return path


# ------------------------------------------------------------------ the compiled decode + clip


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 31, 1000])
@pytest.mark.parametrize("frame_id", ["", "a", "dv", "dvs", "cam0x"])
def test_clipped_decode_equals_reference_decode(n, frame_id):
    rng = np.random.default_rng(n * 7 + len(frame_id))
    t = T0 + rng.integers(-5_000, 5_000, n)  # unsorted, crossing second boundaries
    ev = make_events(rng.integers(0, 700, n), rng.integers(0, 520, n), t, rng.integers(0, 2, n))
    buf = cdr.encode_event_array(ev, W, H, frame_id)
    layout = cdr._event_array_layout(buf)
    ref = clip_to_sensor(cdr.decode_event_array(buf, engine="numpy")[0], W, H)
    out = np.zeros(n + 3, EVENT_DTYPE)
    w, oob, srt, first, last = cdr.decode_event_array_clipped(buf, layout, out, 3, W, H)
    assert (w, oob) == (ref.shape[0], n - ref.shape[0])
    assert out[3:3 + w].tobytes() == ref.tobytes()  # byte for byte
    assert np.all(out[:3] == np.zeros(3, EVENT_DTYPE))  # nothing written before pos
    assert srt == bool(np.all(np.diff(ref["t"]) >= 0))
    if w:
        assert (first, last) == (int(ref["t"][0]), int(ref["t"][-1]))
    # the counting pass of info() sees the same events without decoding them
    assert cdr.event_array_scan(buf, layout, W, H) == (w, oob, int(np.count_nonzero(ref["p"])), srt, first, last)
    # no sensor size: nothing clipped
    w2, oob2, *_ = cdr.decode_event_array_clipped(buf, layout, np.empty(n, EVENT_DTYPE), 0, None, None)
    assert (w2, oob2) == (n, 0)


def test_clipped_decode_refuses_a_small_output():
    ev = make_events([1, 2], [1, 2], [T0, T0 + 1], [0, 1])
    buf = cdr.encode_event_array(ev, W, H)
    with pytest.raises(ValueError):
        cdr.decode_event_array_clipped(buf, cdr._event_array_layout(buf), np.empty(2, EVENT_DTYPE), 1, W, H)


# ------------------------------------------------------------------ reorder without copies


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 400), jitter=st.integers(0, 3000),
       buffer_us=st.integers(0, 6000), n_parts=st.integers(1, 12), honest=st.booleans())
def test_reorder_flagged_equals_reorder(seed, n, jitter, buffer_us, n_parts, honest):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(T0, T0 + 40_000, n))
    if rng.random() < 0.5:
        t = t + rng.integers(0, jitter + 1, n)  # disorder (sometimes none)
    ev = make_events(rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n))
    parts = np.array_split(ev, n_parts)
    flags = [bool(np.all(np.diff(p["t"]) >= 0)) and (honest or rng.random() < 0.5) for p in parts]
    s_ref, s_fast = StreamStats(), StreamStats()
    ref = list(reorder([p.copy() for p in parts], buffer_us, s_ref))
    got = list(reorder_flagged(zip(parts, flags), buffer_us, s_fast))
    cat = (lambda cs: np.concatenate(cs) if cs else ev[:0])
    assert cat(got).tobytes() == cat(ref).tobytes()
    assert s_fast == s_ref
    assert all(int(a["t"][-1]) <= int(b["t"][0]) for a, b in zip(got, got[1:]) if a.shape[0] and b.shape[0])


def test_reorder_flagged_in_order_stream_is_not_copied():
    ev = make_events(np.zeros(3000), np.zeros(3000), T0 + np.arange(3000) * 10, np.zeros(3000))
    parts = np.array_split(ev, 6)
    got = list(reorder_flagged(((p, True) for p in parts), 5_000, StreamStats()))
    assert np.concatenate(got).tobytes() == ev.tobytes()
    assert all(np.shares_memory(g, ev) for g in got)  # views of the input, never concatenated copies


# ------------------------------------------------------------------ the background reader thread


def test_prefetch_passes_items_errors_and_stops_early():
    assert list(prefetch(lambda: iter(range(50)), depth=2)) == list(range(50))

    def bad():
        yield 1
        raise InputError("broken message")

    it = prefetch(bad)
    assert next(it) == 1
    with pytest.raises(InputError, match="broken message"):
        next(it)

    closed = threading.Event()

    def endless():
        try:
            k = 0
            while True:
                yield k
                k += 1
        finally:
            closed.set()

    before = threading.active_count()
    it = prefetch(endless, depth=3)
    assert [next(it) for _ in range(5)] == [0, 1, 2, 3, 4]
    it.close()  # the consumer stops: the thread ends and closes its generator
    assert closed.is_set() and threading.active_count() == before


# ------------------------------------------------------------------ whole files, odd layouts


@pytest.mark.parametrize("disorder", [False, True])
def test_fast_reader_equals_reference_on_odd_packets(tmp_path, disorder):
    rng = np.random.default_rng(21 + disorder)
    n = 60_000
    t = np.sort(rng.integers(T0, T0 + 400_000, n))
    ev = make_events(rng.integers(0, 700, n), rng.integers(0, 500, n), t, rng.integers(0, 2, n))
    packets = _odd_packets(ev, rng)
    if disorder:  # shuffled packets and one packet 40 ms late (dropped by the 10 ms buffer)
        for pk in packets[::5]:
            rng.shuffle(pk)
        packets.append(ev[100:120].copy())
    p = _write(tmp_path / "odd.mcap", packets, rng)
    ref, s_ref = _reference(p, W, H)
    for kw in ({}, {"prefetch": False}, {"batch_events": 700}):
        got, s_got = _read(p, **kw)
        if not kw:
            whole, s_whole = got, s_got  # what info() must count
        if not disorder:
            assert got.tobytes() == ref.tobytes(), kw
            assert s_got == s_ref, kw
            continue
        # out of order: what is late depends on how messages are batched before the reorder buffer, so the
        # reference is events.reorder over the reader's own batches (copies)
        with McapEventSource(p, **kw) as src:
            src.stats = s_b = StreamStats()
            batches = [b.copy() for b, _, oob in src._array_batches() if not s_b.__setattr__(
                "out_of_bounds", s_b.out_of_bounds + oob)]
        ref_b = np.concatenate(list(reorder(batches, 10_000, s_b)))
        assert got.tobytes() == ref_b.tobytes() and s_got == s_b, kw
        assert np.all(np.diff(got["t"]) >= 0) and s_got.reordered > 0 and np.isin(got["t"], ev["t"]).all()
        if kw.get("batch_events"):  # small batches: the late packet comes after its time was passed on
            assert s_got.dropped_late > 0
    assert s_ref.out_of_bounds > 0 and (s_ref.reordered > 0) == disorder and (s_ref.dropped_late > 0) == disorder
    # info: the one-pass scan (in order) or the reorder-buffer scan (disorder) gives the same counts
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        info = McapEventSource(p).info()
    assert info.n_events == whole.shape[0] and info.n_on == int(np.count_nonzero(whole["p"]))
    assert (info.t_start_us, info.t_end_us) == (int(whole["t"][0]), int(whole["t"][-1]) + 1)
    assert info.extra["out_of_bounds"] == s_whole.out_of_bounds
    assert (info.extra["reordered"], info.extra["dropped_late"]) == (s_whole.reordered, s_whole.dropped_late)


def test_time_range_and_early_stop_with_the_thread(tmp_path):
    rng = np.random.default_rng(3)
    n = 40_000
    ev = make_events(rng.integers(0, W, n), rng.integers(0, H, n), np.sort(rng.integers(T0, T0 + 1_000_000, n)),
                     rng.integers(0, 2, n))
    p = _write(tmp_path / "range.mcap", _odd_packets(ev, rng), rng)
    a, b = T0 + 200_000, T0 + 300_000
    before = threading.active_count()
    got, _ = _read(p, batch_events=1000)
    assert got.tobytes() == ev.tobytes()
    with McapEventSource(p, batch_events=1000) as src:
        part = np.concatenate(list(src.chunks(a, b)))
        it = src.chunks()
        next(it)
        it.close()  # a consumer that stops early
    assert part.tobytes() == ev[(ev["t"] >= a) & (ev["t"] < b)].tobytes()
    assert threading.active_count() == before


def test_info_is_cached_until_the_file_changes(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    ev = make_events(rng.integers(0, W, 5000), rng.integers(0, H, 5000), T0 + np.arange(5000) * 20,
                     rng.integers(0, 2, 5000))
    p = _write(tmp_path / "c.mcap", [ev[:2500], ev[2500:]], rng)
    scans = []
    real = McapEventSource._scan_sorted
    monkeypatch.setattr(McapEventSource, "_scan_sorted",
                        lambda self, *a, **kw: scans.append(1) or real(self, *a, **kw))
    src = McapEventSource(p)
    with src:
        first = src.info()
    with src:  # reopened, as cli run then the Runner do
        again = src.info()
    assert again is first and len(scans) == 1 and first.n_events == 5000
    _write(p, [ev[:1000]], rng)  # rewritten: scanned again
    import os

    os.utime(p, ns=(1, 1))  # a different mtime even on coarse clocks
    with src:
        assert src.info().n_events == 1000
    assert len(scans) == 2


def test_simulated_bag_equals_reference(tmp_path):
    from evperiscope.sim.simulator import Simulator

    sim = Simulator.from_scenario("hover-1m", seed=3, duration_s=0.08)
    p = tmp_path / "sim.mcap"
    sim.run_to_mcap(p, duration_s=0.08, progress=False)
    ref, s_ref = _reference(p, sim.camera.width, sim.camera.height)
    got, s_got = _read(p)
    assert ref.shape[0] > 100_000  # a dense recording (about 6 Mev/s)
    assert got.tobytes() == ref.tobytes() and s_got == s_ref


def test_real_events_as_event_arrays_equal_reference(real_dir, tmp_path):
    """The DAVIS346 events of a real bag (EventPacket) rewritten as EventArray messages of odd sizes."""
    src_path = real_dir / "ros2_event_camera" / "test_events_2" / "test_events_2_0.mcap"
    if not src_path.is_file():
        pytest.skip(f"real recording not found: {src_path}")
    with McapEventSource(src_path) as src:
        ev = np.concatenate(list(src.chunks()))
        w, h = src.width, src.height
    rng = np.random.default_rng(5)
    p = _write(tmp_path / "real_as_arrays.mcap", _odd_packets(ev, rng), rng, width=w, height=h)
    ref, s_ref = _reference(p, w, h)
    got, s_got = _read(p)
    assert ref.shape[0] == ev.shape[0] == 571_266
    assert got.tobytes() == ref.tobytes() == ev.tobytes() and s_got == s_ref


def test_chunks_decompressed_ahead_give_the_same_messages(tmp_path):
    from evperiscope.io.ros2 import Bag

    rng = np.random.default_rng(6)
    ev = make_events(rng.integers(0, W, 30_000), rng.integers(0, H, 30_000), T0 + np.arange(30_000) * 7,
                     rng.integers(0, 2, 30_000))
    p = _write(tmp_path / "ahead.mcap", _odd_packets(ev, rng), rng)  # 64 kB chunks: dozens of them

    def msgs(**kw):
        with Bag(p) as bag:
            return [(t, m, ts, bytes(d)) for t, m, ts, d in bag.messages(None, **kw)]

    one = msgs()
    assert len(one) > 30 and msgs(workers=3) == one
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])  # truncated: read in order, up to the cut
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with Bag(cut) as bag:
            part = [(t, m, ts, bytes(d)) for t, m, ts, d in bag.messages(None, workers=3)]
    assert 0 < len(part) < len(one) and part == one[:len(part)]
