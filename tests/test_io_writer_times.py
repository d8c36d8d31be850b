"""Writers either encode a time exactly or refuse it with one error: RAW gaps and limits, negative times."""

from __future__ import annotations

import numpy as np
import pytest

from evperiscope.cli.main import main
from evperiscope.errors import InputError
from evperiscope.events import EVENT_DTYPE
from evperiscope.io import codecs
from evperiscope.io.hdf5 import write_hdf5
from evperiscope.io.prophesee import RawEventSource, RawWriter, write_raw

from _util import random_events

P24 = 1 << 24  # EVT 3 counter period (us)


def _read(p):
    with RawEventSource(p) as src:
        return np.concatenate(list(src.chunks()))


def _gappy(base: int, seed: int = 7) -> np.ndarray:
    """Bursts of events separated by gaps of 40 s, 100 s, exactly one and two counter periods."""
    parts, t = [], base
    for gap in (0, 40_000_000, 100_000_000, P24, 2 * P24, 3):
        t += gap
        burst = random_events(50, seed + len(parts), 640, 480, t, 2_000)
        parts.append(burst)
        t = int(burst["t"][-1])
    return np.concatenate(parts)


BASES = [0, 1_700_000_000_000_000, -123_456_789, P24 - 1_000, (1 << 34) - 150_000_000, 2**63 - 400_000_000]


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("evt", ["3.0", "2.0"])
def test_write_raw_long_gaps_and_far_times_round_trip(tmp_path, evt, base):
    ev = _gappy(base)
    p = tmp_path / "g.raw"
    write_raw(p, ev, 640, 480, evt)
    np.testing.assert_array_equal(_read(p), ev)


@pytest.mark.parametrize("base", BASES)
def test_raw_writer_long_gaps_between_and_inside_writes(tmp_path, base):
    ev = _gappy(base)
    p = tmp_path / "w.raw"
    with RawWriter(p, 640, 480) as w:
        for cut in np.array_split(ev, 7):  # some writes end right before a gap, some hold one
            w.write(cut)
    np.testing.assert_array_equal(_read(p), ev)


def _metavision_times(words: np.ndarray) -> list[int]:
    """Times of ADDR_X events under Metavision's rollover rule: only a TIME_HIGH drop of >= 4085 slots loops."""
    loops, high, low, out = 0, 0, 0, []
    for w in words.tolist():
        code, v = w >> 12, w & 0xFFF
        if code == 0x8:
            if v < high and high - v >= 4085:
                loops += 1
            high = v
        elif code == 0x6:
            low = v
        elif code == 0x2:
            out.append(loops * P24 + (high << 12 | low))
    return out


def test_evt3_rollovers_decode_with_the_strict_rule_too():
    ev = np.zeros(8, EVENT_DTYPE)
    ev["x"] = np.arange(8)
    ev["t"] = [5, P24 - 100, P24 + 50_000, 3 * P24 + 7, 3 * P24 + 4_000_000, 4 * P24 - 1, 4 * P24, 9 * P24 + 123]
    words = np.frombuffer(codecs.encode_evt3(ev), dtype="<u2")
    assert _metavision_times(words) == ev["t"].tolist()
    got, _ = codecs.decode_evt3(words.tobytes(), 640, 480)
    np.testing.assert_array_equal(got, ev)


def test_evt3_random_gaps_near_period_multiples_decode_both_ways():
    rng = np.random.default_rng(5)
    n = 400
    k = rng.integers(0, 4, n)  # whole periods per gap
    jitter = rng.choice([0, 1, 4095, 4096, 4097, 40_000, P24 - 4096 * 11, P24 - 1], n) * rng.integers(0, 2, n)
    gaps = k * P24 + jitter + rng.integers(0, 3, n)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.cumsum(gaps) + int(rng.integers(0, P24))
    ev["t"] += np.arange(n)  # strictly increasing: one ADDR_X word per event
    ev["t"] -= int(ev["t"][0]) >> 24 << 24  # a fresh stream starts in the counter's first period
    ev["x"] = rng.integers(0, 640, n)
    words = np.frombuffer(codecs.encode_evt3(ev), dtype="<u2")
    assert _metavision_times(words) == ev["t"].tolist()
    got, _ = codecs.decode_evt3(words.tobytes(), 640, 480)
    np.testing.assert_array_equal(got["t"], ev["t"])


def test_evt3_payloads_continue_across_a_gap():
    ev = np.zeros(2, EVENT_DTYPE)
    ev["t"] = [P24 - 10, 5 * P24 + 99]
    a = codecs.encode_evt3(ev[:1])
    b = codecs.encode_evt3(ev[1:], prev_sensor_us=int(ev["t"][0]))
    got, st = codecs.decode_evt3(a, 640, 480)
    got2, _ = codecs.decode_evt3(b, 640, 480, st)
    assert got["t"].tolist() + got2["t"].tolist() == ev["t"].tolist()
    with pytest.raises(InputError, match="time-sorted"):
        codecs.encode_evt3(ev[:1], prev_sensor_us=int(ev["t"][1]))


def test_raw_beyond_the_format_limits_is_refused(tmp_path):
    ev = np.zeros(2, EVENT_DTYPE)
    ev["t"] = [0, (1 << 34) + 1]  # a span EVT 2 cannot count
    with pytest.raises(InputError, match="34-bit"):
        write_raw(tmp_path / "a.raw", ev, 640, 480, "2.0")
    ev["t"] = [0, 2**62]  # more rollovers than an EVT 3 payload may hold
    with pytest.raises(InputError, match="rollovers"):
        write_raw(tmp_path / "b.raw", ev, 640, 480, "3.0")
    with RawWriter(tmp_path / "c.raw", 640, 480) as w:
        w.write(ev[1:])
        with pytest.raises(InputError, match="time-sorted"):
            w.write(ev[:1])


# ------------------------------------------------------------------ negative times through `convert`

def _negative_h5(tmp_path):
    ev = random_events(200, 3, 64, 48, t0=-5_000, span_us=10_000)
    p = tmp_path / "neg.h5"
    write_hdf5(p, ev, 64, 48)
    return p, ev


@pytest.mark.parametrize("ext,needle", [("mcap", "negative"), ("aedat4", "negative")])
def test_convert_negative_times_one_error_line(tmp_path, capsys, ext, needle):
    src, _ = _negative_h5(tmp_path)
    out = tmp_path / f"o.{ext}"
    rc = main(["convert", str(src), str(out)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc != 0 and len(lines) == 1 and lines[0].startswith("evperiscope convert: error: "), err
    assert needle in lines[0] and not out.exists()


def test_convert_negative_times_to_raw_round_trips(tmp_path, capsys):
    src, ev = _negative_h5(tmp_path)
    out = tmp_path / "o.raw"
    assert main(["convert", str(src), str(out)]) == 0, capsys.readouterr().err
    np.testing.assert_array_equal(_read(out), ev)


def test_mcap_writer_refuses_times_a_stamp_cannot_hold(tmp_path):
    from evperiscope.io.ros2 import McapWriter

    ev = random_events(10, 4, 64, 48, t0=2**31 * 1_000_000, span_us=100)  # past int32 seconds
    with McapWriter(tmp_path / "a.mcap") as w:
        with pytest.raises(InputError, match="int32 seconds"):
            w.write_events("/dvs/events", ev, 64, 48)
        with pytest.raises(InputError, match="int32 seconds"):
            w.write_pose("/pose", 2**31 * 1_000_000, np.eye(4), "world")
        with pytest.raises(InputError, match="negative"):
            w.write_pose("/pose", -1, np.eye(4), "world")
