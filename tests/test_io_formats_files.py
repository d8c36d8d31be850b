"""File readers and writers: Prophesee RAW, HDF5 (original layout), AEDAT4, TUM; real-file counts; bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from evperiscope.errors import DataWarning, InputError
from evperiscope.events import EVENT_DTYPE, iter_windows
from evperiscope.io import prophesee
from evperiscope.io.aedat4 import Aedat4EventSource, write_aedat4
from evperiscope.io.base import open_source
from evperiscope.io.hdf5 import Hdf5EventSource, Hdf5Writer, write_hdf5
from evperiscope.io.prophesee import RawEventSource, RawWriter, write_raw
from evperiscope.io.tum import read_tum, write_tum

from _util import random_events, real_path

_real = real_path


def _events(n, seed, width=640, height=480, t0=1_700_000_000_000_000, span_us=500000):
    return random_events(n, seed, width, height, t0, span_us)


def _read_all(src):
    with src:
        chunks = list(src.chunks())
    return np.concatenate(chunks) if chunks else np.empty(0, EVENT_DTYPE)


# ------------------------------------------------------------------ real files

@pytest.mark.parametrize("rel,n,w,h", [
    ("prophesee_raw/evt2_640x480_sparks.raw", 521_252, 640, 480),
    ("prophesee_raw/evt3_1280x720_street.raw", 219_596, 1280, 720),
])
def test_real_raw_counts_and_size(rel, n, w, h):
    p = _real(rel)
    with open_source(p) as src:
        assert isinstance(src, RawEventSource)
        inf = src.info()
    assert (inf.width, inf.height) == (w, h)
    assert inf.n_events == n == inf.n_on + inf.n_off
    assert inf.extra["out_of_bounds"] == 0


def test_real_raw_small_blocks_give_identical_stream(monkeypatch):
    p = _real("prophesee_raw/evt3_1280x720_street.raw")
    ref = _read_all(RawEventSource(p))
    monkeypatch.setattr(prophesee, "BLOCK_BYTES", 4 * 1021)
    got = _read_all(RawEventSource(p, chunk_events=5000))
    np.testing.assert_array_equal(got, ref)
    assert np.all(np.diff(ref["t"]) >= 0)


def test_real_aedat4_counts_and_imu():
    p = _real("dvxplorer_aedat4/dvxplorer_320x240_person.aedat4")
    with open_source(p) as src:
        assert isinstance(src, Aedat4EventSource)
        inf = src.info()
    assert inf.n_events == 111_954
    assert inf.extra["n_imu"] == 475
    assert (inf.width, inf.height) == (320, 240)
    assert inf.t_start_us == 1_605_537_493_718_345


def test_real_aedat4_time_range_slice():
    p = _real("dvxplorer_aedat4/dvxplorer_320x240_person.aedat4")
    full = _read_all(Aedat4EventSource(p))
    t0, t1 = int(full["t"][0]) + 100_000, int(full["t"][0]) + 200_000
    with Aedat4EventSource(p) as src:
        part = np.concatenate(list(src.chunks(t0, t1)))
    np.testing.assert_array_equal(part, full[(full["t"] >= t0) & (full["t"] < t1)])


# ------------------------------------------------------------------ RAW

@pytest.mark.parametrize("evt", ["2.0", "3.0"])
def test_raw_roundtrip_and_header(tmp_path, evt):
    ev = _events(30_000, seed=1, t0=1_000_000, span_us=2_000_000)
    p = tmp_path / "a.raw"
    write_raw(p, ev, 640, 480, evt)
    with RawEventSource(p) as src:
        assert (src.width, src.height) == (640, 480)
        assert src.encoding == ("evt2" if evt == "2.0" else "evt3")
        got = np.concatenate(list(src.chunks()))
    np.testing.assert_array_equal(got, ev)


def test_raw_writer_keeps_epoch_times(tmp_path):
    ev = _events(10_000, seed=2)
    p = tmp_path / "b.raw"
    with RawWriter(p, 640, 480) as w:
        w.write(ev[:4000])
        w.write(ev[4000:])
    np.testing.assert_array_equal(_read_all(RawEventSource(p)), ev)


def test_raw_size_from_plugin_name(tmp_path):
    header, _ = b"% evt 3.0\n% plugin_name hal_plugin_gen41_evk3\n", None
    ev = _events(100, seed=3, t0=0, span_us=1000)
    p = tmp_path / "c.raw"
    from evperiscope.io import codecs

    p.write_bytes(header + codecs.encode_evt3(ev))
    with RawEventSource(p) as src:
        assert (src.width, src.height) == (1280, 720)


def test_raw_truncated_mid_word_gives_events_and_warning(tmp_path):
    ev = _events(5000, seed=4, t0=0, span_us=100_000)
    p = tmp_path / "d.raw"
    write_raw(p, ev, 640, 480, "2.0")
    data = p.read_bytes()
    cut = tmp_path / "cut.raw"
    cut.write_bytes(data[: len(data) - 4 * 1000 - 3])  # lose ~1000 words and leave a partial one
    with pytest.warns(DataWarning, match="partial word"):
        got = _read_all(RawEventSource(cut))
    assert 3000 < got.shape[0] < 5000
    np.testing.assert_array_equal(got, ev[: got.shape[0]])
    with pytest.raises(InputError, match="partial word"):
        _read_all(RawEventSource(cut, strict=True))


def test_raw_out_of_sensor_events_dropped_counted_warned(tmp_path):
    ev = _events(3000, seed=5, t0=0, span_us=100_000)
    p = tmp_path / "e.raw"
    write_raw(p, ev, 320, 240, "3.0")  # header says 320x240, events span 640x480
    inside = (ev["x"] < 320) & (ev["y"] < 240)
    src = RawEventSource(p)
    with pytest.warns(DataWarning, match="outside the sensor"):
        got = _read_all(src)
    assert src.stats.out_of_bounds == int((~inside).sum())
    np.testing.assert_array_equal(got, ev[inside])


def test_raw_random_bytes_and_unknown_format(tmp_path):
    rng = np.random.default_rng(6)
    p = tmp_path / "r.raw"
    p.write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes().replace(b"%", b"&"))
    with pytest.raises(InputError, match="not a Prophesee RAW"):
        RawEventSource(p).open()
    q = tmp_path / "f.raw"
    q.write_bytes(b"% format EVT21;height=720;width=1280\n% end\n" + b"\0" * 64)
    with pytest.raises(InputError, match="unsupported RAW event format"):
        RawEventSource(q).open()


# ------------------------------------------------------------------ HDF5

def test_hdf5_layout_is_the_original_tools(tmp_path):
    import h5py

    ev = _events(70_000, seed=7)
    p = tmp_path / "a.h5"
    with Hdf5Writer(p, 640, 480) as w:
        for i in range(0, ev.shape[0], 9000):
            w.write(ev[i:i + 9000])
    with h5py.File(p, "r") as f:  # what the original offline tool does
        g = f["events"]
        assert int(g.attrs["width"]) == 640 and int(g.attrs["height"]) == 480
        assert g["t"].dtype == np.int64 and g["x"].dtype == np.uint16 and g["p"].dtype == np.int8
        assert g["t"].chunks is not None
        np.testing.assert_array_equal(g["x"][:], ev["x"])
        np.testing.assert_array_equal(g["t"][:], ev["t"])
        np.testing.assert_array_equal(g["p"][:], ev["p"])
    np.testing.assert_array_equal(_read_all(Hdf5EventSource(p, chunk_events=10_000)), ev)


def test_hdf5_time_range_and_windows(tmp_path):
    ev = _events(50_000, seed=8)
    p = tmp_path / "b.h5"
    write_hdf5(p, ev, 640, 480)
    t0, t1 = int(ev["t"][0]) + 123_457, int(ev["t"][0]) + 301_000
    with Hdf5EventSource(p, chunk_events=4096) as src:
        part = np.concatenate(list(src.chunks(t0, t1)))
        wins = list(iter_windows(src.chunks(), 5000))
    np.testing.assert_array_equal(part, ev[(ev["t"] >= t0) & (ev["t"] < t1)])
    assert sum(len(w) for w in wins) == ev.shape[0]
    assert all(np.all((w.events["t"] >= w.t0_us) & (w.events["t"] < w.t1_us)) for w in wins)


def test_hdf5_foreign_variants_bool_polarity_root_datasets(tmp_path):
    import h5py

    ev = _events(1000, seed=9)
    p = tmp_path / "c.h5"
    with h5py.File(p, "w") as f:
        f["x"], f["y"], f["ts"] = ev["x"], ev["y"], ev["t"]
        f["polarity"] = np.where(ev["p"] > 0, 1, -1).astype(np.int8)
        f.attrs["width"], f.attrs["height"] = 640, 480
    np.testing.assert_array_equal(_read_all(Hdf5EventSource(p)), ev)


def test_hdf5_without_size_attributes_warns_and_infers(tmp_path):
    import h5py

    ev = _events(1000, seed=10, width=300, height=200)
    p = tmp_path / "d.h5"
    with h5py.File(p, "w") as f:
        g = f.create_group("events")
        for k in "xytp":
            g[k] = ev[k]
    with pytest.warns(DataWarning, match="no width/height"):
        with Hdf5EventSource(p) as src:
            assert (src.width, src.height) == (int(ev["x"].max()) + 1, int(ev["y"].max()) + 1)


def test_hdf5_truncated_gives_the_events_before_the_cut(tmp_path):
    ev = _events(300_000, seed=11)
    p = tmp_path / "e.h5"
    write_hdf5(p, ev, 640, 480)
    data = p.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(DataWarning, match=r"truncated .* lost"):
        got = _read_all(Hdf5EventSource(cut))
    assert 0 < got.shape[0] < ev.shape[0]
    np.testing.assert_array_equal(got, ev[: got.shape[0]])
    with pytest.raises(InputError, match="truncated"):
        Hdf5EventSource(cut, strict=True).open()


def test_hdf5_bad_inputs_one_clear_error(tmp_path):
    import h5py

    rnd = tmp_path / "rand.h5"
    rnd.write_bytes(np.random.default_rng(12).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="not a readable HDF5"):
        Hdf5EventSource(rnd).open()
    q = tmp_path / "nox.h5"
    with h5py.File(q, "w") as f:
        f.create_group("events")["t"] = np.arange(3)
    with pytest.raises(InputError, match="no event datasets x, y, p"):
        Hdf5EventSource(q).open()


def test_topic_selects_hdf5_group_and_is_checked(tmp_path):
    import h5py

    ev = _events(500, seed=21)
    p = tmp_path / "groups.h5"
    write_hdf5(p, ev[:100], 640, 480)
    with h5py.File(p, "a") as f:
        g = f.create_group("left")
        for k in "xytp":
            g[k] = ev[k]
        g.attrs["width"], g.attrs["height"] = 640, 480
    np.testing.assert_array_equal(_read_all(Hdf5EventSource(p, topic="/left")), ev)
    np.testing.assert_array_equal(_read_all(Hdf5EventSource(p)), ev[:100])
    with pytest.raises(InputError, match="no group '/right'"):
        Hdf5EventSource(p, topic="/right").open()
    r = tmp_path / "a.raw"
    write_raw(r, _events(10, seed=22, t0=0), 640, 480)
    with pytest.raises(InputError, match="does not apply"):
        RawEventSource(r, topic="/dvs/events").open()


def test_hdf5_out_of_sensor_dropped_and_counted(tmp_path):
    ev = _events(2000, seed=13)
    p = tmp_path / "f.h5"
    write_hdf5(p, ev, 320, 240)
    inside = (ev["x"] < 320) & (ev["y"] < 240)
    src = Hdf5EventSource(p)
    with pytest.warns(DataWarning, match=f"dropped {int((~inside).sum())} events outside the sensor"):
        got = _read_all(src)
    np.testing.assert_array_equal(got, ev[inside])


def test_hdf5_unsorted_rows_are_reordered_and_counted(tmp_path):
    ev = _events(5000, seed=14, span_us=50_000)
    shuffled = ev.copy()
    rng = np.random.default_rng(15)
    idx = np.arange(ev.shape[0])
    for i in range(0, ev.shape[0] - 10, 10):  # local disorder within ~100 us
        rng.shuffle(idx[i:i + 10])
    shuffled = ev[idx]
    p = tmp_path / "g.h5"
    write_hdf5(p, shuffled, 640, 480)
    src = Hdf5EventSource(p, chunk_events=777)
    with pytest.warns(DataWarning, match="out of time order"):
        got = _read_all(src)
    np.testing.assert_array_equal(got["t"], ev["t"])
    assert src.stats.reordered > 0 and src.stats.dropped_late == 0


# ------------------------------------------------------------------ AEDAT4

def test_aedat4_roundtrip(tmp_path):
    ev = _events(20_000, seed=16, width=346, height=260)
    p = tmp_path / "a.aedat4"
    write_aedat4(p, ev, 346, 260)
    with Aedat4EventSource(p) as src:
        assert (src.width, src.height) == (346, 260)
        inf = src.info()
        got = np.concatenate(list(src.chunks()))
    np.testing.assert_array_equal(got, ev)
    assert inf.n_events == 20_000 and inf.extra["n_imu"] == 0


def test_aedat4_bad_inputs(tmp_path):
    rnd = tmp_path / "r.aedat4"
    rnd.write_bytes(b"#!AER-DAT4.0\r\n" + np.random.default_rng(17).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="AEDAT4"):
        Aedat4EventSource(rnd).open()
    ev = _events(20_000, seed=18)
    p = tmp_path / "t.aedat4"
    write_aedat4(p, ev, 640, 480)
    cut = tmp_path / "cut.aedat4"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(InputError, match="AEDAT4"):
        _read_all(Aedat4EventSource(cut))
    with pytest.raises(InputError, match="no event stream 'nope'"):
        Aedat4EventSource(p, topic="nope").open()


# ------------------------------------------------------------------ TUM

def test_tum_roundtrip_exact_microseconds(tmp_path):
    from evperiscope.geometry import T_from_pose

    rng = np.random.default_rng(19)
    T = np.stack([T_from_pose(*rng.normal(size=3), *rng.uniform(-3, 3, 3)) for _ in range(20)])
    t_us = 1_700_000_000_000_000 + np.cumsum(rng.integers(1, 10_000, 20))
    p = tmp_path / "gt.tum"
    write_tum(p, t_us, T, comment="ground truth\nT_cam_body")
    text = p.read_text().splitlines()
    assert text[0] == "# ground truth" and text[1] == "# T_cam_body"
    first = text[3].split()
    assert len(first) == 8 and first[0] == f"{t_us[0] // 10**6}.{t_us[0] % 10**6:06d}"
    t2, T2 = read_tum(p)
    np.testing.assert_array_equal(t2, t_us)
    np.testing.assert_allclose(T2, T, atol=1e-7)


def test_tum_reads_evo_style_and_rejects_bad_lines(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("# comment\n\n1.5 1 2 3 0 0 0 1\n2.0000005 0 0 0 0 0 1 0\n")
    t, T = read_tum(p)
    assert t.tolist() == [1_500_000, 2_000_001]
    np.testing.assert_allclose(T[1][:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    q = tmp_path / "b.txt"
    q.write_text("1.0 1 2 3 0 0 0\n")
    with pytest.raises(InputError, match=":1: expected 8 values"):
        read_tum(q)
    q.write_text("1.0 1 2 nan 0 0 0 1\n")
    with pytest.raises(InputError, match="non-finite"):
        read_tum(q)


def test_open_source_sniffs_magic_without_extension(tmp_path):
    ev = _events(100, seed=20)
    h = tmp_path / "noext_h5"
    write_hdf5(h, ev, 640, 480)
    r = tmp_path / "noext_raw"
    write_raw(r, _events(100, seed=20, t0=0), 640, 480, "2.0")
    with open_source(h) as src:
        assert isinstance(src, Hdf5EventSource)
    with open_source(r) as src:
        assert isinstance(src, RawEventSource)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(_read_all(open_source(h)), ev)


def test_readers_memory_is_bounded_by_chunks_not_file(tmp_path, monkeypatch):
    """Peak traced memory while streaming a 4x larger file stays the same (chunk- and block-bound)."""
    import tracemalloc

    monkeypatch.setattr(prophesee, "BLOCK_BYTES", 1 << 18)

    def peak(make):
        tracemalloc.start()
        n = 0
        with make() as src:
            for c in src.chunks():
                n += c.shape[0]
        _, pk = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return n, pk

    peaks = {}
    for n in (300_000, 1_200_000):
        ev = _events(n, seed=23, span_us=n // 5)
        rel = ev.copy()
        rel["t"] -= rel["t"][0]
        h5, raw = tmp_path / f"{n}.h5", tmp_path / f"{n}.raw"
        write_hdf5(h5, ev, 640, 480)
        write_raw(raw, rel, 640, 480, "3.0")
        for name, make in (("hdf5", lambda: Hdf5EventSource(h5, chunk_events=20_000)),
                           ("raw", lambda: RawEventSource(raw, chunk_events=20_000))):
            got, pk = peak(make)
            assert got == n
            peaks.setdefault(name, []).append(pk)
    for name, (small, big) in peaks.items():
        assert big < 1.3 * small + 1e6, (name, small, big)
        assert big < 0.5 * 1_200_000 * EVENT_DTYPE.itemsize, (name, big)  # far below the whole recording
