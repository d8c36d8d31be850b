"""Soak: a live loopback DV stream replayed at real time through ``run --rrd --serve``, its memory sampled.

A server thread on 127.0.0.1 (ephemeral port) speaks the AEDAT4 network
stream (:mod:`evperiscope.io.dvnet`) and replays a recording in 5 ms packets
paced by the wall clock, lap after lap with the timestamps shifted on, for
``minutes``; then it closes the connection, which ends the run. The run is
``evperiscope run dv://... --rrd FILE --serve`` in a subprocess; its resident
memory (and its children's: the Rerun server) is sampled every second. The
figure that counts is the run's growth after the warm-up (the first minute,
or a third of a shorter soak): target under :data:`TARGET_GROWTH_MB`.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..report import Report

TARGET_GROWTH_MB = 20.0
PACKET_US = 5000
_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_RECORDING = _ROOT / "recordings" / "hover-2m_0.2s.mcap"


def _load(recording: Path):
    from ..events import concat
    from ..io.base import open_source

    if not Path(recording).exists():
        raise InputError(f"{recording}: no such recording to replay")
    with open_source(recording) as src:
        ev = concat(list(src.chunks()))
        w, h = src.width, src.height
    if ev.shape[0] == 0:
        raise InputError(f"{recording}: no events to replay")
    return ev, int(w), int(h)


class ReplayServer:
    """Serves one client the recording's events at real time for ``seconds``, then closes."""

    def __init__(self, ev: np.ndarray, width: int, height: int, seconds: float) -> None:
        from ..io.dvnet import encode_event_packet, encode_io_header

        self.ev, self.seconds = ev, float(seconds)
        self.header = encode_io_header(width, height, "soak")
        self._encode = encode_event_packet
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.srv.settimeout(0.5)
        self.url = f"dv://127.0.0.1:{self.srv.getsockname()[1]}"
        self.stop = threading.Event()
        self.connected_at: float | None = None
        self.events_sent = 0
        self.thread = threading.Thread(target=self._serve, name="soak-replay", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn = None
        while conn is None and not self.stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
        if conn is None:
            return
        try:
            self._replay(conn)
        except OSError:
            pass
        finally:
            conn.close()

    def _replay(self, conn) -> None:
        t = self.ev["t"]
        t0, lap_us = int(t[0]), int(t[-1]) - int(t[0]) + PACKET_US
        edges = np.arange(t0, t0 + lap_us + 1, PACKET_US)
        cuts = np.searchsorted(t, edges)
        conn.sendall(self.header)
        self.connected_at = start = time.monotonic()
        k = 0
        while not self.stop.is_set():
            lap, j = divmod(k, len(cuts) - 1)
            due = start + (lap * lap_us + j * PACKET_US) / 1e6
            if due - start >= self.seconds:
                return
            wait = due - time.monotonic()
            if wait > 0 and self.stop.wait(wait):
                return
            part = self.ev[cuts[j]:cuts[j + 1]].copy()
            if part.shape[0]:
                part["t"] += lap * lap_us
                conn.sendall(self._encode(part))
                self.events_sent += part.shape[0]
            k += 1

    def close(self) -> None:
        self.stop.set()
        self.srv.close()
        self.thread.join(2.0)


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _children(pid: int) -> list[int]:
    out = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return out


def _sample(proc, server: ReplayServer, seconds: float, sample_s: float) -> list[tuple[float, float, float]]:
    """(seconds since the stream started, run RSS MB, children RSS MB) every ``sample_s`` until the run ends."""
    samples = []
    deadline = time.monotonic() + seconds + 120.0  # start-up, the run's own wind-down
    while proc.poll() is None and time.monotonic() < deadline:
        if server.connected_at is not None:
            kids = sum(_rss_mb(c) for c in _children(proc.pid))
            samples.append((time.monotonic() - server.connected_at, _rss_mb(proc.pid), kids))
        time.sleep(sample_s)
    return samples


def soak(minutes: float = 30.0, recording: str | Path | None = None, warmup_s: float = 60.0,
         sample_s: float = 1.0, out_dir: str | Path | None = None) -> Report:
    """Run the soak and report the run's memory over time (growth after the warm-up against the target)."""
    if not 0 < minutes < float("inf"):
        raise InputError(f"--minutes must be a positive number, got {minutes}")
    seconds = 60.0 * minutes
    warm = min(float(warmup_s), seconds / 3.0)
    ev, w, h = _load(Path(recording) if recording else DEFAULT_RECORDING)
    tmp = tempfile.TemporaryDirectory(prefix="evperiscope-soak-") if out_dir is None else None
    out = Path(out_dir or tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    server = ReplayServer(ev, w, h, seconds)
    paths = [str(_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))  # the run uses this very package
    log = open(out / "run.log", "w+")
    cmd = [sys.executable, "-m", "evperiscope", "run", server.url, "--rrd", str(out / "soak.rrd"), "--serve",
           "--no-progress"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        samples = _sample(proc, server, seconds, sample_s)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        server.close()
        log.seek(0)
        text = log.read()
        log.close()
        if tmp is not None:
            tmp.cleanup()
    return _report(samples, warm, seconds, proc.returncode, text, server.events_sent)


def _report(samples, warm: float, seconds: float, rc: int, log_text: str, sent: int) -> Report:
    rep = Report(f"evperiscope bench soak: {seconds / 60:g} min of a live loopback stream through run --rrd --serve")
    arr = np.array(samples, dtype=float).reshape(-1, 3)
    after = arr[arr[:, 0] >= warm]
    base = float(after[0, 1]) if after.shape[0] else float("nan")
    growth = float(after[-1, 1] - base) if after.shape[0] else float("nan")
    peak_growth = float(after[:, 1].max() - base) if after.shape[0] else float("nan")
    t = rep.table("memory of the run (MB)", ["samples", "warm-up s", "RSS at warm-up", "RSS at end", "growth",
                                             "max growth", "children max", "target growth"])
    t.add(int(arr.shape[0]), warm, base, float(after[-1, 1]) if after.shape[0] else float("nan"), growth,
          peak_growth, float(arr[:, 2].max()) if arr.shape[0] else float("nan"), TARGET_GROWTH_MB)
    ok = rc == 0 and after.shape[0] >= 2 and growth < TARGET_GROWTH_MB
    rep.notes.append(f"growth after the warm-up: {growth:.1f} MB ({'within' if ok else 'NOT within'} the "
                     f"{TARGET_GROWTH_MB:g} MB target); run exit code {rc}; {sent} events sent")
    tail = [ln for ln in log_text.splitlines() if ln.strip()][-3:]
    rep.notes += [f"run: {ln}" for ln in tail]
    rep.data.update({"ok": ok, "exit_code": rc, "warmup_s": warm, "growth_mb": growth, "max_growth_mb": peak_growth,
                     "events_sent": sent, "samples": arr.tolist(), "target_growth_mb": TARGET_GROWTH_MB})
    return rep


__all__ = ["TARGET_GROWTH_MB", "ReplayServer", "soak"]
