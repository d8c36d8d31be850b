"""Malformed DV network peers on loopback: one clear line or warning, never a crash, a hang or a balloon.

A scripted peer (``_Peer``, a thread on 127.0.0.1 with an ephemeral port)
sends each connection a list of byte strings, pauses and a final close or
hold. The in-process tests check what the source delivers and says; the
subprocess tests run ``evperiscope run dv://...`` (where an abort would
otherwise kill the test process) and compare its peak RSS with a clean run.
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from evperiscope.errors import DataWarning, InputError
from evperiscope.events import EVENT_DTYPE, concat
from evperiscope.io.base import open_source
from evperiscope.io.dvnet import (DV_EVENT, MAX_PACKET_BYTES, StreamFormatError, decode_event_packet,
                                  encode_event_packet, encode_io_header, parse_io_header)

pytestmark = pytest.mark.timeout(60)

W, H = 320, 240
ROOT = Path(__file__).resolve().parents[1]


def _packets(seed: int, n: int, per: int = 500, span_us: int = 2000, t0: int = 1_700_000_000_000_000):
    """``n`` seeded, time-sorted packets of ``per`` events inside the sensor, ``span_us`` each."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        e = np.empty(per, dtype=EVENT_DTYPE)
        e["t"] = np.sort(rng.integers(t0 + k * span_us, t0 + (k + 1) * span_us, per))
        e["x"], e["y"], e["p"] = rng.integers(0, W, per), rng.integers(0, H, per), rng.integers(0, 2, per)
        out.append(e)
    return out


class _Peer:
    """Serves ``script`` to every connection: bytes are sent, a float sleeps, "hold" keeps it open."""

    def __init__(self, *scripts):
        self.scripts = list(scripts)
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen()
        self.port = self.srv.getsockname()[1]
        self.url = f"dv://127.0.0.1:{self.port}"
        self.stop = threading.Event()
        self.conns: list[socket.socket] = []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        k = 0
        while not self.stop.is_set():
            try:
                c, _ = self.srv.accept()
            except OSError:
                return
            self.conns.append(c)
            script = self.scripts[min(k, len(self.scripts) - 1)]
            k += 1
            threading.Thread(target=self._play, args=(c, script), daemon=True).start()

    def _play(self, c, script):
        try:
            for item in script:
                if self.stop.is_set():
                    break
                if item == "hold":
                    self.stop.wait()
                elif callable(item):
                    item(c, self.stop)
                elif isinstance(item, float):
                    time.sleep(item)
                else:
                    c.sendall(item)
        except OSError:
            pass
        finally:
            c.close()

    def close(self):
        self.stop.set()
        self.srv.close()
        for c in self.conns:
            c.close()
        self.thread.join(2)


@pytest.fixture
def peer():
    made = []

    def make(*scripts):
        p = _Peer(*scripts)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


HEADER = encode_io_header(W, H, "Fuzz")


def _read_all(url, t_end_us=None, **kw):
    """Every event the source delivers (up to ``t_end_us``), the warnings it gave, and the source."""
    got = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        with open_source(url, max_latency_ms=None, reorder_buffer_us=0, **kw) as src:
            for ch in src.chunks(t_end_us=t_end_us):
                got.append(ch)
    return concat(got) if got else np.zeros(0, EVENT_DTYPE), [str(w.message) for w in caught], src


def test_encoder_and_decoder_round_trip_and_refuse_bad_flatbuffers():
    ev = _packets(1, 1, per=7)[0]
    pkt = encode_event_packet(ev)
    sid, size = struct.unpack("<ii", pkt[:8])
    a = decode_event_packet(bytearray(pkt[8:]))
    assert (sid, size) == (0, len(pkt) - 8) and a.dtype == DV_EVENT
    np.testing.assert_array_equal(a["timestamp"], ev["t"])
    np.testing.assert_array_equal(a["x"], ev["x"])
    h = parse_io_header(HEADER)
    assert (h.width, h.height, h.camera, h.streams, h.event_stream) == (W, H, "Fuzz", {0: "EVTS"}, 0)
    body = bytearray(pkt[8:])
    body[28:32] = struct.pack("<I", 1 << 30)  # the vector's length: far past the buffer
    with pytest.raises(StreamFormatError, match="overrun"):
        decode_event_packet(body)
    WRONG_ID = b"EVTZ"  # a flatbuffer file identifier that is not the event packet's
    with pytest.raises(StreamFormatError, match="identifier"):
        decode_event_packet(bytearray(pkt[8:16]) + WRONG_ID + pkt[20:])
    with pytest.raises(StreamFormatError, match="resolution"):
        parse_io_header(encode_io_header(100_000, 10))


@pytest.mark.parametrize("compression", ["LZ4", "ZSTD"])
def test_compressed_streams_decode(peer, compression):
    pk = _packets(2, 4)
    p = peer([encode_io_header(W, H, "Fuzz", compression=compression)]
             + [encode_event_packet(e, compression=compression) for e in pk])
    rec, msgs, src = _read_all(p.url)
    np.testing.assert_array_equal(rec, concat(pk))


def test_send_then_close_delivers_every_complete_packet(peer):
    pk = _packets(3, 30)
    whole = b"".join(encode_event_packet(e) for e in pk)
    p = peer([HEADER + whole + encode_event_packet(pk[0])[:100]])  # everything at once, a torn last packet
    rec, msgs, src = _read_all(p.url)
    np.testing.assert_array_equal(rec, concat(pk))
    assert src.stop_reason == "disconnected" and src.stats.packets_received == 30
    assert any("middle of a packet (100 bytes of it lost)" in m for m in msgs), msgs
    assert any("writer disconnected" in m for m in msgs), msgs


_BAD_TAILS = {
    "garbage": (np.random.default_rng(9).integers(0, 256, 4096, dtype=np.uint8).tobytes(), "undeclared stream"),
    "negative size": (struct.pack("<ii", 0, -16) + b"\0" * 64, "packet size -16"),
    "huge size": (struct.pack("<ii", 0, 0x7FFFFFFF), f"expected 12..{MAX_PACKET_BYTES}"),
    "wrong stream id": (struct.pack("<ii", 3, 64) + b"\0" * 64, "undeclared stream 3"),
    "tiny size": (struct.pack("<ii", 0, 4) + b"\0" * 4, "packet size 4"),
}


@pytest.mark.parametrize("name", list(_BAD_TAILS))
def test_broken_framing_ends_with_one_line_after_the_good_packets(peer, name):
    tail, why = _BAD_TAILS[name]
    pk = _packets(4, 5)
    p = peer([HEADER, *(encode_event_packet(e) for e in pk), tail, "hold"])
    rec, msgs, src = _read_all(p.url, stall_timeout_s=5)
    np.testing.assert_array_equal(rec, concat(pk))  # what arrived complete before the break
    ended = [m for m in msgs if "live stream ended" in m]
    assert len(ended) == 1 and why in ended[0] and "\n" not in ended[0], msgs
    with pytest.raises(InputError, match="live stream ended") as ei:  # strict: the same line as an error
        with open_source(p.url, strict=True, max_latency_ms=None) as s2:
            list(s2.chunks())
    assert "\n" not in str(ei.value)


def test_corrupt_packet_contents_are_skipped_and_counted(peer):
    pk = _packets(5, 6)
    raw = [bytearray(encode_event_packet(e)) for e in pk]
    raw[1][8 + 8:8 + 12] = b"ZZZZ"  # packet 1: its flatbuffer identifier flipped
    raw[2][8 + 32 + 16 * 10 + 7] ^= 0x40  # packet 2, event 10: a high timestamp byte flipped (years away)
    off = 8 + 32 + 16 * 20  # packet 3, event 20: 0.3 s ahead of its neighbours (within a second of the rest)
    struct.pack_into("<q", raw[3], off, int(pk[3]["t"][20]) + 300_000)
    p = peer([HEADER, *map(bytes, raw)])
    rec, msgs, src = _read_all(p.url)
    want = concat([pk[0], np.delete(pk[2], 10), np.delete(pk[3], 20), *pk[4:]])
    np.testing.assert_array_equal(rec, want)
    assert src.stats.packets_corrupt == 1 and src.stats.events_bad_time == 2
    assert any("skipped 1 corrupt packets" in m for m in msgs) and any("corrupt timestamp" in m for m in msgs)


@pytest.mark.parametrize("head,why", [
    (HEADER[:20], "sent no complete header"),  # a partial header, then silence
    (struct.pack("<I", 0xFFFFFFF0) + b"IOHE", "header size of"),  # a huge header size field
    (b"HTTP/1.1 200 OK\r\n\r\n" + b"x" * 64, "header size of"),
    (struct.pack("<I", 40) + b"\0" * 40, "not an AEDAT4 stream header"),
], ids=["partial", "huge size", "http", "zeros"])
def test_bad_headers_are_one_line_errors_within_the_connect_timeout(peer, head, why):
    p = peer([head, "hold"])
    t0 = time.monotonic()
    with pytest.raises(InputError, match="not a DV event stream") as ei:
        with open_source(p.url, connect_timeout_s=0.5):
            pass
    assert time.monotonic() - t0 < 2.5 and why in str(ei.value) and "\n" not in str(ei.value)


def test_a_stall_is_noticed_within_two_seconds(peer):
    pk = _packets(6, 3)
    p = peer([HEADER, *(encode_event_packet(e) for e in pk), encode_event_packet(pk[0])[:50], "hold"])
    t0 = time.monotonic()
    rec, msgs, src = _read_all(p.url, stall_timeout_s=1.0)
    dt = time.monotonic() - t0
    assert 1.0 <= dt < 3.0, dt
    np.testing.assert_array_equal(rec, concat(pk))
    assert src.stop_reason.startswith("stalled")
    assert any("no complete packet for 1 s" in m for m in msgs), msgs


def test_reconnect_after_a_stall_continues_the_stream(peer):
    pk = _packets(7, 7)
    first = [HEADER, *(encode_event_packet(e) for e in pk[:3]), "hold"]
    second = [HEADER, *(encode_event_packet(e) for e in pk[3:]), "hold"]  # the last packet ends the read
    p = peer(first, second)
    rec, msgs, src = _read_all(p.url, t_end_us=int(pk[-1]["t"][0]), stall_timeout_s=0.5, reconnect=True)
    np.testing.assert_array_equal(rec, concat(pk[:-1]))
    assert src.stop_reason == "t_end"
    assert any("no complete packet for 0.5 s; reconnecting" in m for m in msgs), msgs
    assert any(m.endswith("reconnected") for m in msgs), msgs


@pytest.mark.parametrize("argv,says", [
    (["run", str(ROOT / "recordings" / "hover-2m_0.2s.mcap"), "--stall-s", "1"], "apply to a dv://HOST:PORT source"),
    (["run", "dv://127.0.0.1:9", "--stall-s", "0"], "stall timeout must be a positive number"),
    (["run", "dv://127.0.0.1:9", "--stall-s", "nan"], "stall timeout must be a positive number"),
])
def test_live_options_are_checked(capsys, argv, says):
    from evperiscope.cli.main import main

    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err, err


# -- `evperiscope run dv://...` in a subprocess ---------------------------------------------------------------

def _flood(seconds: float, per: int = 2000):
    """A peer action: packets as fast as the socket takes them for ``seconds``, stamped with the wall clock."""
    a = np.zeros(per, dtype=DV_EVENT)
    rng = np.random.default_rng(8)
    a["x"], a["y"] = rng.integers(0, W, per), rng.integers(0, H, per)
    spread = np.sort(rng.integers(0, 100, per))
    body = struct.pack("<I", 16) + b"EVTS\0\0" + struct.pack("<HHHiII", 6, 8, 4, 6, 4, per)
    head = struct.pack("<ii", 0, len(body) + 4 + a.nbytes) + struct.pack("<I", len(body) + a.nbytes)

    def act(c, stop):
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds and not stop.is_set():
            a["timestamp"] = 1_700_000_000_000_000 + int((time.monotonic() - t0) * 1e6) + spread
            c.sendall(head + body + a.tobytes())
    return act


def _flipped(seed: int, n: int) -> list[bytes]:
    """Seeded packets with five random bytes of each (after its 8-byte header) flipped."""
    rng = np.random.default_rng(seed)
    out = []
    for e in _packets(seed, n):
        b = bytearray(encode_event_packet(e))
        for i in rng.integers(8, len(b), 5):
            b[i] ^= int(rng.integers(1, 256))
        out.append(bytes(b))
    return out


def _run_cli(url, *extra, timeout_s=45):
    """``evperiscope run URL`` in a subprocess: (return code, stderr, peak RSS in MB)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "evperiscope", "run", url, "--no-progress", *extra],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env, cwd=str(ROOT))
    timer = threading.Timer(timeout_s, proc.kill)
    timer.start()
    err = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    timer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, err, usage.ru_maxrss / 1024.0


_CLEAN = [HEADER, *(encode_event_packet(e) for e in _packets(10, 20))]
_PEERS = {
    "garbage after the header": ([HEADER, _BAD_TAILS["garbage"][0]], 0, "undeclared stream"),
    "huge packet size": ([*_CLEAN, _BAD_TAILS["huge size"][0], "hold"], 0, "packet size 2147483647"),
    "flipped packet bytes": ([HEADER, *_flipped(11, 40)], 0, "live stream ended"),
    "flood": ([HEADER, _flood(3.0)], 0, "dropped"),
    "partial header": ([HEADER[:30], "hold"], 1, "not a DV event stream"),
}


@pytest.fixture(scope="module")
def clean_rss():
    p = _Peer(_CLEAN)
    try:
        rc, err, rss = _run_cli(p.url)
    finally:
        p.close()
    assert rc == 0 and "10000 events" in err, err
    return rss


@pytest.mark.slow
@pytest.mark.parametrize("name", list(_PEERS))
def test_cli_run_survives_a_malformed_peer(peer, clean_rss, name):
    script, want_rc, says = _PEERS[name]
    p = peer(script)
    rc, err, rss = _run_cli(p.url, "--stall-s", "2")
    assert rc == want_rc, (rc, err)
    assert "Traceback" not in err and says in err, err
    if rc:
        assert err.strip().startswith("evperiscope run: error:") and len(err.strip().splitlines()) == 1, err
    assert rss < clean_rss + 200, (rss, clean_rss)


@pytest.mark.slow
def test_bench_soak_reports_the_runs_memory(tmp_path, capsys):
    """A few seconds of the soak: the replay reaches the run, RSS is sampled, the report has its figures."""
    import json

    from evperiscope.cli.main import main

    rc = main(["bench", "soak", "--minutes", "0.05", "--warmup-s", "1", "--out-dir", str(tmp_path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    d = out["data"]
    assert d["exit_code"] == 0 and d["events_sent"] > 0 and len(d["samples"]) >= 3, d
    assert d["warmup_s"] == 1 and d["growth_mb"] is not None and d["target_growth_mb"] == 20
    assert (tmp_path / "soak.rrd").stat().st_size > 0 and "events" in (tmp_path / "run.log").read_text()
