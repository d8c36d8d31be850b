"""evperiscope.events: exact half-open windows whatever the packetization, empty windows, reorder buffer."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evperiscope.errors import DataWarning, InputError
from evperiscope.events import (EVENT_DTYPE, StreamStats, clip_to_sensor, iter_windows, make_events,
                                rechunk_by_time, reorder)

T0 = 1_700_000_000_000_000


def _stream(n, seed, span_us=300_000, t0=T0, gap=None):
    rng = np.random.default_rng(seed)
    t = t0 + np.sort(rng.integers(0, span_us, n))
    if gap is not None:  # a silent stretch [a, b) with no events
        a, b = gap
        t = t[(t < t0 + a) | (t >= t0 + b)]
    m = t.shape[0]
    return make_events(rng.integers(0, 640, m), rng.integers(0, 480, m), t, rng.integers(0, 2, m))


def _summary(windows):
    return [(w.index, w.t0_us, w.t1_us, w.events.tobytes()) for w in windows]


@pytest.mark.parametrize("window_us", [5000, 1000, 3333])
def test_packets_of_1_3_100_ms_give_identical_windows(window_us):
    ev = _stream(40_000, seed=1, gap=(100_000, 140_000))
    ref = _summary(iter_windows([ev], window_us))
    for packet_us in (1000, 3000, 100_000):
        got = _summary(iter_windows(rechunk_by_time(ev, packet_us), window_us))
        assert got == ref, packet_us
    assert sum(len(np.frombuffer(r[3], EVENT_DTYPE)) for r in ref) == ev.shape[0]


def test_windows_are_exact_half_open_and_contiguous():
    ev = _stream(20_000, seed=2)
    wins = list(iter_windows(rechunk_by_time(ev, 1700), 5000))
    t0 = int(ev["t"][0])
    for k, w in enumerate(wins):
        assert w.index == k and w.t0_us == t0 + k * 5000 and w.t1_us == w.t0_us + 5000
        assert np.all(w.events["t"] >= w.t0_us) and np.all(w.events["t"] < w.t1_us)
    assert np.array_equal(np.concatenate([w.events for w in wins]), ev)


def test_events_on_a_boundary_belong_to_the_window_that_starts_there():
    t = np.array([0, 4999, 5000, 9999, 10000, 10001]) + T0
    ev = make_events(np.zeros(6), np.zeros(6), t)
    wins = list(iter_windows([ev], 5000))
    assert [w.events["t"].tolist() for w in wins] == [[T0, T0 + 4999], [T0 + 5000, T0 + 9999],
                                                       [T0 + 10000, T0 + 10001]]


def test_empty_windows_are_yielded_through_gaps_and_until_t_end():
    ev = _stream(5000, seed=3, span_us=100_000, gap=(20_000, 60_000))
    wins = list(iter_windows(rechunk_by_time(ev, 3000), 5000, t0_us=T0 - 10_000, t_end_us=T0 + 150_000))
    assert [w.index for w in wins] == list(range(len(wins)))
    assert wins[0].t0_us == T0 - 10_000 and len(wins[0]) == 0 and len(wins[1]) == 0
    assert wins[-1].t1_us >= T0 + 150_000 and wins[-1].t0_us < T0 + 150_000
    empty = [w for w in wins if len(w) == 0]
    assert len(empty) >= 2 + 7  # the 2 leading windows and the 7 whole windows inside the 40 ms gap
    inside_gap = [w for w in wins if w.t0_us >= T0 + 20_000 and w.t1_us <= T0 + 60_000]
    assert inside_gap and all(len(w) == 0 for w in inside_gap)
    assert sum(len(w) for w in wins) == ev.shape[0]


def test_no_events_with_bounds_still_yields_windows():
    wins = list(iter_windows([], 5000, t0_us=0, t_end_us=20_000))
    assert [(w.t0_us, w.t1_us, len(w)) for w in wins] == [(0, 5000, 0), (5000, 10000, 0), (10000, 15000, 0),
                                                          (15000, 20000, 0)]
    assert list(iter_windows([], 5000)) == []


def test_unsorted_input_is_rejected_and_bad_window():
    ev = _stream(100, seed=4)
    with pytest.raises(InputError, match="reorder"):
        list(iter_windows([ev[::-1]], 5000))
    with pytest.raises(InputError, match="reorder"):
        list(iter_windows([ev[50:], ev[:50]], 5000))
    with pytest.raises(InputError):
        list(iter_windows([ev], 0))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 600), window_us=st.integers(1, 20_000),
       cuts=st.lists(st.integers(0, 600), max_size=12))
def test_any_packetization_gives_identical_windows(seed, n, window_us, cuts):
    ev = _stream(n, seed=seed, span_us=60_000)
    ref = _summary(iter_windows([ev], window_us, t0_us=T0, t_end_us=T0 + 60_000))
    idx = sorted(set(min(c, n) for c in cuts))
    parts = np.split(ev, idx)
    got = _summary(iter_windows(parts, window_us, t0_us=T0, t_end_us=T0 + 60_000))
    assert got == ref
    assert len(ref) == -(-60_000 // window_us)


# ------------------------------------------------------------------ reorder

def _locally_shuffled(ev, seed, block):
    rng = np.random.default_rng(seed)
    idx = np.arange(ev.shape[0])
    for i in range(0, ev.shape[0], block):
        rng.shuffle(idx[i:i + block])
    return ev[idx]


def test_reorder_sorts_within_buffer_and_counts():
    ev = _stream(20_000, seed=5, span_us=200_000)
    mixed = _locally_shuffled(ev, 6, 20)  # disorder of ~200 us
    stats = StreamStats()
    out = list(reorder(np.array_split(mixed, 37), 10_000, stats))
    got = np.concatenate(out)
    assert np.array_equal(got["t"], ev["t"])
    assert np.array_equal(np.sort(got, order=["t", "x", "y", "p"]), np.sort(ev, order=["t", "x", "y", "p"]))
    assert stats.reordered > 0 and stats.dropped_late == 0
    # chunks come out monotone, so windows can consume them
    assert all(int(a["t"][-1]) <= int(b["t"][0]) for a, b in zip(out, out[1:]))
    assert sum(len(w) for w in iter_windows(out, 5000)) == ev.shape[0]


def test_reorder_drops_and_counts_events_older_than_the_buffer():
    a = make_events(np.zeros(3), np.zeros(3), [T0, T0 + 50_000, T0 + 100_000])
    late = make_events(np.ones(2), np.ones(2), [T0 + 10_000, T0 + 95_000])  # 90 ms late, 5 ms late
    stats = StreamStats()
    got = np.concatenate(list(reorder([a, late], 20_000, stats)))
    assert got["t"].tolist() == [T0, T0 + 50_000, T0 + 95_000, T0 + 100_000]
    assert stats.dropped_late == 1 and stats.reordered == 1
    with pytest.warns(DataWarning) as rec:
        stats.warn("test")
    msgs = sorted(str(w.message) for w in rec)
    assert msgs == ["test: 1 events arrived out of time order and were re-sorted",
                    "test: dropped 1 events older than the reorder buffer"]


def test_reorder_of_sorted_stream_is_identity_and_silent():
    ev = _stream(10_000, seed=7)
    stats = StreamStats()
    got = np.concatenate(list(reorder(rechunk_by_time(ev, 3000), 10_000, stats)))
    assert np.array_equal(got, ev)
    assert stats == StreamStats()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 500), jitter=st.integers(0, 3000),
       buffer_us=st.integers(0, 8000), n_parts=st.integers(1, 9))
def test_reorder_property_sorted_and_conserved(seed, n, jitter, buffer_us, n_parts):
    rng = np.random.default_rng(seed)
    ev = _stream(n, seed=seed, span_us=50_000)
    ev["t"] += rng.integers(0, jitter + 1, n)  # arrival order kept, timestamps jittered
    stats = StreamStats()
    out = [c for c in reorder(np.array_split(ev, n_parts), buffer_us, stats)]
    got = np.concatenate(out) if out else ev[:0]
    assert np.all(np.diff(got["t"]) >= 0)
    assert got.shape[0] + stats.dropped_late == n
    if jitter <= buffer_us:  # disorder within the buffer: nothing lost
        assert stats.dropped_late == 0
        assert np.array_equal(np.sort(got["t"]), np.sort(ev["t"]))


def test_clip_to_sensor_counts():
    ev = make_events([0, 639, 640, 5], [0, 479, 1, 480], [1, 2, 3, 4])
    stats = StreamStats()
    got = clip_to_sensor(ev, 640, 480, stats)
    assert got["t"].tolist() == [1, 2] and stats.out_of_bounds == 2


def test_a_long_gap_is_skipped_with_a_warning_not_walked():
    """A corrupt timestamp an hour ahead costs 2 s of empty windows and one warning, never 720,000 windows."""
    import warnings

    from evperiscope.errors import DataWarning
    from evperiscope.events import EVENT_DTYPE, MAX_GAP_US, iter_windows

    ev = np.zeros(4, dtype=EVENT_DTYPE)
    ev["t"] = [0, 10, 3_600_000_000, 3_600_000_007]
    for chunks in ([ev], [ev[:2], ev[2:]]):  # the gap inside one chunk, and between two
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            wins = list(iter_windows(chunks, window_us=5000))
        assert len(wins) == 1 + MAX_GAP_US // 5000 + 1
        assert [len(w) for w in (wins[0], wins[-1])] == [2, 2]
        assert wins[-1].index == 3_600_000_000 // 5000 and wins[-1].t0_us == 3_600_000_000
        assert sum(issubclass(c.category, DataWarning) for c in caught) == 1
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        tail = list(iter_windows([ev[:2]], window_us=5000, t_end_us=10**15))
    assert len(tail) == 1 + MAX_GAP_US // 5000


def test_impossible_timestamps_are_dropped_with_a_warning():
    """A timestamp near the int64 limit (a flipped high bit) is dropped: window ends must not overflow."""
    import warnings

    from evperiscope.errors import DataWarning
    from evperiscope.events import EVENT_DTYPE, iter_windows

    ev = np.zeros(3, dtype=EVENT_DTYPE)
    ev["t"] = [0, 10, np.iinfo(np.int64).max - 3]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        wins = list(iter_windows([ev], window_us=5000))
    assert [len(w) for w in wins] == [2]
    assert any(issubclass(c.category, DataWarning) and "impossible" in str(c.message) for c in caught)
