"""``evperiscope bench io``: decode (and encode / write) throughput per recording format.

Synthetic events are generated in the run (seeded: uniform pixels of a
640 x 480 sensor, sorted times at about 5 Mev/s, random polarity), encoded in
every format, then decoded through the same code paths the readers use:
the codecs alone on realistic packets (about 1 ms each, state carried across
packets) and the full file readers (chunks, clipping, reorder buffer). When
the real recordings of ``../shared/data/real`` are present their full read is
timed too. Each figure is the best of ``--repeats`` runs; numba kernels are
compiled (cached) and warmed up first. A second table gives the peak traced
memory (tracemalloc) while streaming each synthetic file: it depends on the
chunk and block sizes, not on the recording's length.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..events import EVENT_DTYPE, rechunk_by_time
from ..report import Report

W, H = 640, 480  # the synthetic sensor
REAL_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
REAL_FILES = [
    ("EventPacket evt3 (.db3, real)", "ros2_event_camera/test_events_1"),
    ("EventPacket libcaer_cmp (.mcap, real)", "ros2_event_camera/test_events_2/test_events_2_0.mcap"),
    ("Prophesee EVT 2.0 RAW (real)", "prophesee_raw/evt2_640x480_sparks.raw"),
    ("Prophesee EVT 3.0 RAW (real)", "prophesee_raw/evt3_1280x720_street.raw"),
    ("AEDAT4 (real)", "dvxplorer_aedat4/dvxplorer_320x240_person.aedat4"),
]


def synthetic_events(n: int, seed: int = 0, width: int = 640, height: int = 480,
                     rate_ev_s: float = 5e6, t0_us: int = 1_700_000_000_000_000) -> np.ndarray:
    """Seeded, time-sorted synthetic events (uniform pixels, Poisson-like times)."""
    rng = np.random.default_rng(seed)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["t"] = t0_us + np.sort(rng.integers(0, max(1, int(n / rate_ev_s * 1e6)), n))
    ev["p"] = rng.integers(0, 2, n)
    return ev


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _drain(src_factory) -> int:
    n = 0
    with src_factory() as src:
        for c in src.chunks():
            n += c.shape[0]
    return n


def _peak_mb(make) -> float:
    import tracemalloc

    tracemalloc.start()
    try:
        _drain(make)
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


class _Rates:
    """The decode-throughput table and its ``{"format [path]": events/s}`` dict, filled row by row."""

    def __init__(self, rep: Report):
        self.tab = rep.table("decode throughput", ["format", "path", "events", "time_s", "Mev_per_s"])
        self.data: dict[str, float] = {}

    def add(self, fmt: str, path: str, count: int, dt: float) -> None:
        rate = count / dt if dt > 0 else float("inf")
        self.tab.add(fmt, path, count, dt, rate / 1e6)
        self.data[f"{fmt} [{path}]"] = rate


def _event_array(rates: _Rates, rep: Report, n: int, reps: int, seed: int) -> None:
    """EventArray CDR (the io-ros extra): skipped with a note when it is not installed."""
    try:
        from .decode import bench_decode

        for name, rate in bench_decode(n_events=n, repeats=reps, seed=seed):
            rates.add("EventArray (dv_ros2_msgs)", name, n, n / rate)
    except ImportError as exc:
        rep.notes.append(f"EventArray benchmark skipped: {exc}")


def _event_packets(rates: _Rates, rep: Report, ev: np.ndarray, reps: int) -> None:
    """The EventPacket codecs on about 1 ms packets, state carried across packets, and their encoders."""
    from ..io import codecs

    n = ev.shape[0]
    tb0 = int(ev["t"][0]) * 1000
    for enc in ("evt3", "libcaer_cmp", "libcaer", "mono"):
        packets = []
        for pkt in rechunk_by_time(ev, 1000):  # ~1 ms packets, like the drivers
            tb = tb0 if enc == "evt3" else int(pkt["t"][0]) * 1000
            packets.append((codecs.encode(enc, pkt, tb), tb))
        dec = codecs.get_decoder(enc)

        def decode_all(packets=packets, dec=dec):
            st = None
            k = 0
            for buf, tb in packets:
                out, st = dec(buf, W, H, st, tb)
                k += out.shape[0]
            return k

        got = decode_all()  # warm-up (numba compile) + check
        if got != n:
            rep.notes.append(f"{enc}: decoded {got} of {n} events (round trip mismatch)")
        rates.add(f"EventPacket {enc}", "codec, 1 ms packets", n, _best(decode_all, reps))
        t_enc = _best(lambda enc=enc: [codecs.encode(enc, p, int(p["t"][0]) * 1000 if enc != "evt3" else tb0)
                                       for p in rechunk_by_time(ev, 1000)], 1)
        rates.add(f"EventPacket {enc}", "encoder, 1 ms packets", n, t_enc)


def _files(rates: _Rates, rep: Report, ev: np.ndarray, reps: int) -> dict[str, float]:
    """Prophesee RAW, HDF5 and AEDAT4 files written and read back; returns the peak traced MB while
    streaming each one (a second table)."""
    from ..io import codecs
    from ..io.aedat4 import Aedat4EventSource, write_aedat4
    from ..io.hdf5 import Hdf5EventSource, write_hdf5
    from ..io.prophesee import RawEventSource, write_raw

    n = ev.shape[0]
    peaks: dict[str, float] = {}
    rel = ev.copy()
    rel["t"] -= rel["t"][0]  # RAW test files carry camera-clock times
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for evt, enc in (("2.0", "evt2"), ("3.0", "evt3")):
            p = d / f"bench_{enc}.raw"
            write_raw(p, rel, W, H, evt)
            payload = p.read_bytes()
            dec = codecs.get_decoder(enc)
            dec(payload, W, H)  # warm-up
            rates.add(f"Prophesee {enc.upper()} RAW", "codec, whole payload", n,
                      _best(lambda: dec(payload, W, H), reps))
            rates.add(f"Prophesee {enc.upper()} RAW", "RawEventSource.chunks", n,
                      _best(lambda p=p: _drain(lambda: RawEventSource(p)), reps))
        p = d / "bench.h5"
        rates.add("HDF5 (original layout)", "write_hdf5", n, _best(lambda: write_hdf5(p, ev, W, H), 1))
        rates.add("HDF5 (original layout)", "Hdf5EventSource.chunks", n,
                  _best(lambda: _drain(lambda: Hdf5EventSource(p)), reps))
        m = min(n, 300_000)  # the AEDAT4 writer fills dv EventStores per event
        p = d / "bench.aedat4"
        rates.add("AEDAT4", "write_aedat4 (dv-processing, push_back per event)", m,
                  _best(lambda: write_aedat4(p, ev[:m], W, H), 1))
        rates.add("AEDAT4", "Aedat4EventSource.chunks (checked packets)", m,
                  _best(lambda: _drain(lambda: Aedat4EventSource(p)), reps))

        # peak memory while streaming (numpy allocations, tracemalloc): bounded by chunk / block sizes
        mem = rep.table("peak memory while streaming", ["reader", "events", "recording_MB", "peak_MB"])
        for label, make, count in (
                ("Hdf5EventSource (chunk_events 100k)", lambda: Hdf5EventSource(d / "bench.h5", chunk_events=100_000), n),
                ("RawEventSource EVT3 (chunk_events 100k)", lambda: RawEventSource(d / "bench_evt3.raw", chunk_events=100_000), n),
                ("Aedat4EventSource", lambda: Aedat4EventSource(d / "bench.aedat4"), m)):
            pk = _peak_mb(make)
            mem.add(label, count, count * EVENT_DTYPE.itemsize / 1e6, pk)
            peaks[label] = pk
    return peaks


def _real(rates: _Rates, rep: Report, reps: int) -> None:
    """The full read of the real recordings of ``REAL_DIR`` that are present."""
    import warnings

    from ..io.base import open_source

    if not REAL_DIR.is_dir():
        rep.notes.append(f"real recordings not found at {REAL_DIR}; synthetic data only")
        return
    for fmt, relpath in REAL_FILES:
        p = REAL_DIR / relpath
        if not p.exists():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cnt = _drain(lambda p=p: open_source(p))
            dt = _best(lambda p=p: _drain(lambda: open_source(p)), reps)
        rates.add(fmt, "open_source(...).chunks", cnt, dt)


def report(n_events: int = 1_000_000, repeats: int = 3, seed: int = 0, real: bool = True) -> Report:
    """Decode (and encode / write) throughput of every format on ``n_events`` seeded synthetic events,
    best of ``repeats``; ``real``: the real recordings too, when present."""
    n = max(1000, int(n_events))
    reps = max(1, int(repeats))
    ev = synthetic_events(n, seed)
    rep = Report(f"evperiscope bench io: decode throughput ({n:,} synthetic events, best of {reps})")
    rates = _Rates(rep)
    _event_array(rates, rep, n, reps, seed)
    _event_packets(rates, rep, ev, reps)
    peaks = _files(rates, rep, ev, reps)
    if real:
        _real(rates, rep, reps)
    rep.notes.append("target: EventArray decoding >= 5 Mev/s (issue 2); "
                     "rates are events/s of the whole path named, on this machine, in this run")
    rep.data["events_per_s"] = rates.data
    rep.data["peak_MB"] = peaks
    rep.data["n_events"] = n
    return rep
