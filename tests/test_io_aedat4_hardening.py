"""Damaged AEDAT4 files: the reader checks the framing itself and ends at the first bad packet.

A small file written by the project's own writer (ten LZ4 event packets) is damaged in known ways
(cut, wrong stream id, impossible size, zeroed or flipped bytes, edited header) and read in process
with exact expectations; then seeded mutations of it go through ``info``, ``info --quick`` and ``run``
in a subprocess under a memory cap and a watchdog: exit 0 or 1, no traceback, at most one error line.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from _util import random_events, real_path

from evperiscope.errors import DataWarning, InputError
from evperiscope.events import EVENT_DTYPE
from evperiscope.io.aedat4 import Aedat4EventSource, Aedat4Writer
from evperiscope.io.aedat4_file import fb_field, read_header

W, H = 64, 48
PER_PACKET = 1000
N_PACKETS = 10
REAL = "dvxplorer_aedat4/dvxplorer_320x240_person.aedat4"


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, np.ndarray]:
    ev = random_events(PER_PACKET * N_PACKETS, seed=41, width=W, height=H, span_us=1_000_000)
    p = tmp_path_factory.mktemp("aedat4") / "base.aedat4"
    with Aedat4Writer(p, W, H) as w:
        for i in range(0, ev.shape[0], PER_PACKET):
            w.write(ev[i:i + PER_PACKET])  # one packet per write
    return p, ev


def _packets(data: bytes) -> list[tuple[int, int, int]]:
    """(header offset, stream id, size) of every packet before the data table."""
    hdr_end = 18 + struct.unpack_from("<i", data, 14)[0]
    fb = data[18:hdr_end]
    pos = struct.unpack_from("<q", fb, fb_field(fb, struct.unpack_from("<I", fb, 0)[0], 1))[0]
    out, at = [], hdr_end
    while at < (pos if pos > 0 else len(data)):
        sid, n = struct.unpack_from("<ii", data, at)
        out.append((at, sid, n))
        at += 8 + n
    return out


def _read(p: Path) -> tuple[np.ndarray, list[str]]:
    """All events of ``p`` and the DataWarnings reading them gave."""
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        with Aedat4EventSource(p) as src:
            ev = np.concatenate([np.zeros(0, EVENT_DTYPE), *src.chunks()])
    return ev, [str(w.message) for w in got if issubclass(w.category, DataWarning)]


def _damaged(tmp_path: Path, data: bytes | bytearray, name: str = "bad.aedat4") -> Path:
    p = tmp_path / name
    p.write_bytes(bytes(data))
    return p


def test_packets_as_written(base):
    p, ev = base
    pk = _packets(p.read_bytes())
    assert [sid for _, sid, _ in pk] == [0] * N_PACKETS
    got, warns = _read(p)
    np.testing.assert_array_equal(got, ev)
    assert warns == []


def test_matches_dv_processing_on_the_real_recording():
    """Our packet decoder against dv-processing's own reader, event for event."""
    import dv_processing as dv

    p = real_path(REAL)
    rec = dv.io.MonoCameraRecording(str(p))
    ref = []
    while (b := rec.getNextEventBatch("events")) is not None:
        ref.append(b.numpy())
    ref = np.concatenate(ref)
    with Aedat4EventSource(p, reorder_buffer_us=0) as src:
        raw = np.concatenate(list(src._raw_chunks()))
        inf = src.info()
    for ours, theirs in (("t", "timestamp"), ("x", "x"), ("y", "y")):
        np.testing.assert_array_equal(raw[ours], ref[theirs])
    np.testing.assert_array_equal(raw["p"], ref["polarity"] > 0)
    assert (inf.n_events, inf.extra["n_imu"], inf.extra["camera"]) == (111_954, 475, "DVXplorer_DXB00010")


@pytest.mark.parametrize("k", [1, 4, 9])
def test_cut_file_keeps_the_whole_packets(base, tmp_path, k):
    p, ev = base
    data = p.read_bytes()
    at = _packets(data)[k][0]
    for cut in (at + 3, at + 100):  # inside packet k's header; inside its payload
        got, warns = _read(_damaged(tmp_path, data[:cut]))
        np.testing.assert_array_equal(got, ev[:k * PER_PACKET])
        assert len(warns) == 1 and f"cut off at byte {at}" in warns[0] and f"the {k * PER_PACKET:,} events" in warns[0]


@pytest.mark.parametrize("sid, size", [(7, None), (-1, None), (0, 2**31 - 1), (0, -5), (0, 0), (0, (64 << 20) + 1)])
def test_bad_packet_header_ends_the_stream_there(base, tmp_path, sid, size):
    p, ev = base
    data = bytearray(p.read_bytes())
    at, _, n = _packets(bytes(data))[3]
    struct.pack_into("<ii", data, at, sid, n if size is None else size)
    got, warns = _read(_damaged(tmp_path, data))
    np.testing.assert_array_equal(got, ev[:3 * PER_PACKET])
    assert len(warns) == 1 and f"at byte {at}" in warns[0]


def test_zeroed_payload(base, tmp_path):
    p, ev = base
    data = bytearray(p.read_bytes())
    at, _, n = _packets(bytes(data))[5]
    bad = bytearray(data)
    bad[at + 8:at + 8 + n] = bytes(n)  # a zeroed payload: no LZ4 frame
    got, warns = _read(_damaged(tmp_path, bad))
    np.testing.assert_array_equal(got, ev[:5 * PER_PACKET])
    assert len(warns) == 1 and "does not decompress" in warns[0]
    first = _packets(bytes(data))[0]
    data[first[0] + 8:first[0] + 8 + first[2]] = bytes(first[2])  # the first packet: nothing usable
    with pytest.raises(InputError, match="no event before it"):
        _read(_damaged(tmp_path, data))


def _header_edit(data: bytes, old: bytes, new: bytes) -> bytearray:
    """``data`` with ``old`` replaced by ``new`` inside the infoNode XML (same length: no size to fix)."""
    assert len(old) == len(new) and data.count(old) == 1
    return bytearray(data.replace(old, new))


@pytest.mark.parametrize("old, new, match", [
    (b'"sizeX" type="int">64<', b'"sizeX" type="int">6x<', "sensor size '6x'"),
    (b'key="originalOutputName"', b'key="originalOutputNamX"', "no event stream"),  # no stream names
    (b"</dv>", b"</dX>", "stream description"),
])
def test_edited_info_xml_is_one_error(base, tmp_path, old, new, match):
    p, _ = base
    with pytest.raises(InputError, match=match):
        _read(_damaged(tmp_path, _header_edit(p.read_bytes(), old, new)))


def test_sensor_size_is_bounded(base, tmp_path):
    p, _ = base
    old = b'key="sizeX" type="int">64</attr>'
    for v, ok in ((b"8192", True), (b"9000", False), (b"0000", False), (b"-100", False)):
        # 'int' -> 'i' keeps the length: the flatbuffer's offsets stay valid (the reader ignores the type)
        q = _damaged(tmp_path, _header_edit(p.read_bytes(), old, b'key="sizeX" type="i">' + v + b"</attr>"))
        if ok:
            assert read_header(q).by_name()["events"].width == 8192
        else:
            with pytest.raises(InputError, match=r"sensor size of -?\d+ px \(accepted: 1\.\.8192\)"):
                Aedat4EventSource(q).open()


def test_header_size_and_compression_code(base, tmp_path):
    p, _ = base
    data = bytearray(p.read_bytes())
    for n in (0, -1, 2**31 - 1, len(data)):
        bad = bytearray(data)
        struct.pack_into("<i", bad, 14, n)
        with pytest.raises(InputError, match="AEDAT4"):
            Aedat4EventSource(_damaged(tmp_path, bad)).open()
    fb = bytes(data[18:18 + struct.unpack_from("<i", data, 14)[0]])
    comp = 18 + fb_field(fb, struct.unpack_from("<I", fb, 0)[0], 0)
    struct.pack_into("<i", data, comp, 9)
    with pytest.raises(InputError, match="unknown compression code 9"):
        Aedat4EventSource(_damaged(tmp_path, data)).open()


def test_a_wrong_table_position_does_not_cut_the_packets(base, tmp_path):
    p, ev = base
    data = bytearray(p.read_bytes())
    fb = bytes(data[18:18 + struct.unpack_from("<i", data, 14)[0]])
    pos_at = 18 + fb_field(fb, struct.unpack_from("<I", fb, 0)[0], 1)
    struct.pack_into("<q", data, pos_at, _packets(bytes(data))[5][0] + 20)  # inside packet 5
    got, warns = _read(_damaged(tmp_path, data))
    np.testing.assert_array_equal(got, ev)  # the table itself then reads as a bad packet at the end
    assert len(warns) == 1 and "unknown stream id" in warns[0]


def _recompressed(data: bytes, compression: int) -> bytes:
    """The LZ4 file ``data`` with every packet stored under ``compression`` (0 none, 1 LZ4, 3 Zstd), no data table."""
    import lz4.frame
    import zstandard

    hdr_end = 18 + struct.unpack_from("<i", data, 14)[0]
    head = bytearray(data[:hdr_end])
    fb = bytes(head[18:])
    root = struct.unpack_from("<I", fb, 0)[0]
    struct.pack_into("<i", head, 18 + fb_field(fb, root, 0), compression)
    struct.pack_into("<q", head, 18 + fb_field(fb, root, 1), -1)
    out = [bytes(head)]
    for at, sid, n in _packets(data):
        raw = lz4.frame.decompress(data[at + 8:at + 8 + n])
        body = {0: raw, 1: lz4.frame.compress(raw)}.get(compression) or zstandard.ZstdCompressor().compress(raw)
        out.append(struct.pack("<ii", sid, len(body)) + body)
    return b"".join(out)


@pytest.mark.parametrize("compression", [0, 3])
def test_uncompressed_and_zstd_packets(base, tmp_path, compression):
    p, ev = base
    data = _recompressed(p.read_bytes(), compression)
    got, warns = _read(_damaged(tmp_path, data))
    np.testing.assert_array_equal(got, ev)
    assert warns == []
    got, warns = _read(_damaged(tmp_path, data + b"\x05" * 11))  # no table: appended bytes are a bad packet
    np.testing.assert_array_equal(got, ev)
    assert len(warns) == 1


def _shift_times(data: bytes, k: int, index: slice, dt_us: int) -> bytes:
    """``data`` (LZ4 packets, no table) with the times of events ``index`` of packet ``k`` moved by ``dt_us``."""
    import lz4.frame

    from evperiscope.io.aedat4_file import EVENT_STRUCT, fb_vector

    at, sid, n = _packets(data)[k]
    raw = bytearray(lz4.frame.decompress(data[at + 8:at + 8 + n]))
    fb = bytes(raw[4:])
    vec, count = fb_vector(fb, struct.unpack_from("<I", fb, 0)[0], 0, EVENT_STRUCT.itemsize)
    a = np.frombuffer(bytes(raw), EVENT_STRUCT, count=count, offset=4 + vec).copy()
    a["t"][index] += dt_us
    raw[4 + vec:4 + vec + a.nbytes] = a.tobytes()
    body = lz4.frame.compress(bytes(raw))
    return data[:at] + struct.pack("<ii", sid, len(body)) + body + data[at + 8 + n:]


@pytest.mark.parametrize("index, dt_us, kept", [
    (slice(-1, None), 1 << 27, 4),  # the last event 134 s late: seen at the next packet, both dropped
    (slice(0, 1), -(1 << 27), 3),  # packet 4's first event 134 s early: it and packet 3 dropped
    (slice(500, 501), 1 << 40, 4),  # an event in the middle 12 days late: packet 4 out of order
    (slice(None), 300_000_000, N_PACKETS),  # packets 4.. 5 min later (a pause of the camera): kept
    (slice(None), 1 << 30, 3),  # packets 4.. 18 min later: over MAX_GAP_US, packet 3 dropped too
])
def test_time_field_damage(base, tmp_path, index, dt_us, kept):
    p, ev = base
    data = _shift_times(_recompressed(p.read_bytes(), 1), 4, index, dt_us)
    for k in range(5, N_PACKETS if index == slice(None) else 5):
        data = _shift_times(data, k, index, dt_us)
    got, warns = _read(_damaged(tmp_path, data))
    if kept == N_PACKETS:
        assert got.shape[0] == ev.shape[0] and warns == []
    else:
        np.testing.assert_array_equal(got, ev[:kept * PER_PACKET])
        assert len(warns) == 1 and "packet at byte" in warns[0]


def test_decoded_packet_size_is_capped(base, tmp_path):
    """A packet that would decode to 100 MiB (an LZ4 bomb of 0.4 MiB) is refused at the 64 MiB cap."""
    import resource

    import lz4.frame

    p, ev = base
    data = _recompressed(p.read_bytes(), 1)  # LZ4 again, without a table: packets can change size
    at, _, n = _packets(data)[2]
    bomb = lz4.frame.compress(struct.pack("<I", 100 << 20) + bytes(100 << 20))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    got, warns = _read(_damaged(tmp_path, data[:at] + struct.pack("<ii", 0, len(bomb)) + bomb + data[at + 8 + n:]))
    np.testing.assert_array_equal(got, ev[:2 * PER_PACKET])
    assert len(warns) == 1 and "over 64 MiB decoded" in warns[0]
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 200 << 10  # KiB


def test_appended_garbage_after_the_table_and_a_bad_table(base, tmp_path):
    p, ev = base
    data = p.read_bytes()
    rng = np.random.default_rng(42)
    q = _damaged(tmp_path, data + rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
    got, warns = _read(q)
    np.testing.assert_array_equal(got, ev)
    assert warns == []
    with Aedat4EventSource(q) as src:
        quick = src.quick_info()
    assert quick.n_events == ev.shape[0]
    hdr = read_header(p)
    bad = bytearray(data)
    bad[hdr.table_pos:] = bytes(len(bad) - hdr.table_pos)  # a zeroed table: quick counts instead
    with pytest.warns(DataWarning, match="a packet size of 0 bytes"):  # the zeros read as a packet
        with Aedat4EventSource(_damaged(tmp_path, bad)) as src:
            quick = src.quick_info()
    assert quick.exact is True and quick.n_events == ev.shape[0]


# ------------------------------------------------------------------ seeded mutations through the CLI

DRIVER = r"""
import contextlib, faulthandler, io, json, sys, traceback
from evperiscope.cli.main import main
for f in sys.argv[1:]:
    for cmd in (["info"], ["info", "--quick"], ["run", "--no-progress"]):
        print(json.dumps({"start": f, "cmd": cmd}), flush=True)
        faulthandler.dump_traceback_later(20, exit=True)  # a hang ends the process: no result line
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = main([*cmd, f])
            except BaseException:
                rc = "exception"
                traceback.print_exc(file=err)
        faulthandler.cancel_dump_traceback_later()
        print(json.dumps({"file": f, "cmd": cmd, "rc": rc, "stderr": err.getvalue()}), flush=True)
"""


def _limit_memory() -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))


def _mutate(data: bytes, kind: str, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    hdr_end = 18 + struct.unpack_from("<i", data, 14)[0]
    if kind == "bytes":
        for i in rng.integers(0, len(b), rng.integers(1, 8)):
            b[i] = rng.integers(0, 256)
    elif kind == "bits":
        for i in rng.integers(0, len(b), rng.integers(1, 8)):
            b[i] ^= 1 << int(rng.integers(0, 8))
    elif kind == "cut":
        b = b[:rng.integers(0, len(b))]
    elif kind == "zeros":
        i = int(rng.integers(0, len(b)))
        n = min(len(b) - i, int(rng.integers(1, 4000)))
        b[i:i + n] = bytes(n)
    elif kind == "append":
        b += rng.integers(0, 256, int(rng.integers(1, 4000)), dtype=np.uint8).tobytes()
    elif kind == "header":
        for i in rng.integers(0, hdr_end, rng.integers(1, 5)):
            b[i] = rng.integers(0, 256)
    else:  # a packet header field set to an extreme value
        at, _, _ = _packets(data)[int(rng.integers(0, N_PACKETS))]
        v = int(rng.choice([-1, 0, 1, 2**31 - 1, -(2**31), 1 << 24, 99]))
        struct.pack_into("<i", b, at + 4 * int(rng.integers(0, 2)), v)
    return bytes(b)


KINDS = ["bytes", "bits", "cut", "zeros", "append", "header", "packet_header"]


def test_seeded_mutations_through_info_and_run(base, tmp_path):
    """30 mutations (seeded), each through info, info --quick and run: exit 0 or 1, no traceback."""
    p, _ = base
    data = p.read_bytes()
    rng = np.random.default_rng(43)
    files = []
    for i in range(30):
        q = tmp_path / f"m{i:02d}_{KINDS[i % len(KINDS)]}.aedat4"
        q.write_bytes(_mutate(data, KINDS[i % len(KINDS)], rng))
        files.append(str(q))
    results, rcs = [], {0: 0, 1: 0}
    for batch in (files[:15], files[15:]):
        proc = subprocess.run([sys.executable, "-c", DRIVER, *batch], capture_output=True, text=True,
                              timeout=300, preexec_fn=_limit_memory, cwd=Path(__file__).parents[1])
        lines = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
        done = [r for r in lines if "rc" in r]
        assert proc.returncode == 0 and len(done) == 3 * len(batch), (
            f"driver exit {proc.returncode} at {lines[-1] if lines else None}: {proc.stderr[-2000:]}")
        results += done
    for r in results:
        what = f"{Path(r['file']).name} {' '.join(r['cmd'])}: {r['stderr']!r}"
        assert r["rc"] in (0, 1), what
        assert "Traceback" not in r["stderr"], what
        assert sum(": error:" in ln for ln in r["stderr"].splitlines()) == (r["rc"] == 1), what
        rcs[r["rc"]] += 1
    assert rcs[0] > 10 and rcs[1] > 10  # both ends reached: kept data with warnings, and refusals


def test_cli_exit_code_on_a_cut_file(base, tmp_path):
    """The installed entry point itself: a cut file is a warning and exit 0; a damaged header exit 1."""
    p, _ = base
    data = p.read_bytes()
    cut = _damaged(tmp_path, data[:len(data) // 2], "cut.aedat4")
    bad = _damaged(tmp_path, data[:16] + b"\xff\xff" + data[18:], "bad.aedat4")
    out = subprocess.run([sys.executable, "-m", "evperiscope", "info", str(cut)], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).parents[1])
    assert out.returncode == 0 and out.stderr.count("warning: cut.aedat4: truncated or corrupt AEDAT4") == 1
    out = subprocess.run([sys.executable, "-m", "evperiscope", "info", str(bad)], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).parents[1])
    assert out.returncode == 1 and out.stderr.strip().count("\n") == 0 and "AEDAT4" in out.stderr
