"""Prophesee RAW files (EVT 2.0 / EVT 3.0): streaming reader, a streaming EVT 3.0 writer and write_raw.

A RAW file is an ASCII header of ``% key value`` lines (``% evt 3.0``,
``% format EVT3;height=720;width=1280``, ``% geometry 1280x720``,
``% plugin_name hal_plugin_gen41_evk3``, ..., optionally ``% end``) followed by
the raw word stream. The reader decodes it in fixed-size blocks with the
stateful codecs of :mod:`evperiscope.io.codecs`, so memory stays bounded.

Sensor size comes from the header (``geometry``, ``format`` options, or
``Width``/``Height``), else from the sensor named by ``plugin_name`` /
``system_ID``; when none of these is known, from a scan of the largest
address (with a warning).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..events import EVENT_DTYPE, check_sensor_size
from . import codecs
from ._stream import finish_stream, scan_counts, warn
from .source import EventSource, SourceInfo

BLOCK_BYTES = 1 << 20  # multiple of 4: whole EVT2 / EVT3 words; bounds memory per block
PROBE_BYTES = 1 << 16  # quick_info: bytes decoded per probe (the tail and the rollover probes)
MAX_PROBES = 256  # quick_info: more probes than this (a very long EVT 3 file): the full scan instead
MAX_TAIL_BYTES = 1 << 22  # quick_info: the tail span grows up to this while it holds no event
_BACK_TOLERANCE_US = 1 << 16  # quick_info: a span may start this much before the previous one ended

# sensor generation named in plugin_name -> size
_PLUGIN_SIZES = [
    ("imx636", (1280, 720)), ("imx646", (1280, 720)), ("gen41", (1280, 720)), ("gen4", (1280, 720)),
    ("imx8", (640, 512)), ("genx320", (320, 320)), ("gen31", (640, 480)), ("gen3", (640, 480)),
]
# Prophesee system_ID -> size (the evaluation kits of the sensors above)
_SYSTEM_SIZES = {20: (640, 480), 21: (640, 480), 26: (640, 480), 28: (640, 480), 30: (640, 480),
                 31: (640, 480), 32: (640, 480), 48: (1280, 720), 49: (1280, 720), 51: (1280, 720),
                 52: (1280, 720), 53: (1280, 720)}


def read_header(fh) -> tuple[dict[str, str], int]:
    """Parse the ``%`` header; returns (keys, byte offset of the payload)."""
    header: dict[str, str] = {}
    offset = 0
    fh.seek(0)
    while True:
        first = fh.read(1)
        if first != b"%":
            break
        line = first + fh.readline()
        offset += len(line)
        text = line[1:].decode("latin-1").strip()
        if text == "end":
            break
        if text:
            key, _, value = text.partition(" ")
            header[key] = value.strip()
    return header, offset


def header_format(header: dict[str, str]) -> tuple[str | None, int | None, int | None]:
    """(encoding 'evt2' | 'evt3' | None, width, height) from the header keys."""
    enc = None
    w = h = None
    evt = header.get("evt", "")
    if evt.startswith("2"):
        enc = "evt2"
    elif evt.startswith("3"):
        enc = "evt3"
    fmt = header.get("format", "")
    if fmt:
        parts = fmt.split(";")
        name = parts[0].strip().upper()
        if name in ("EVT2", "EVT20", "EVT2.0"):
            enc = "evt2"
        elif name in ("EVT3", "EVT30", "EVT3.0"):
            enc = "evt3"
        elif name and enc is None:
            enc = name.lower()
        for p in parts[1:]:
            k, _, v = p.partition("=")
            if k.strip() == "width" and v.strip().isdigit():
                w = int(v)
            elif k.strip() == "height" and v.strip().isdigit():
                h = int(v)
    m = re.match(r"\s*(\d+)\s*[xX]\s*(\d+)", header.get("geometry", ""))
    if m:
        w, h = int(m.group(1)), int(m.group(2))
    if w is None and header.get("Width", "").isdigit() and header.get("Height", "").isdigit():
        w, h = int(header["Width"]), int(header["Height"])
    if w is None:
        plugin = header.get("plugin_name", "").lower()
        for key, size in _PLUGIN_SIZES:
            if key in plugin:
                w, h = size
                break
    if w is None and header.get("system_ID", "").isdigit():
        size = _SYSTEM_SIZES.get(int(header["system_ID"]))
        if size:
            w, h = size
    return enc, w, h


class RawEventSource(EventSource):
    """Prophesee RAW (EVT 2.0 / 3.0) reader, streaming in blocks of ``BLOCK_BYTES``."""

    format = "prophesee-raw"

    def __init__(self, path, topic=None, strict=False, **kw) -> None:
        super().__init__(path, topic=topic, strict=strict, **kw)
        self.header: dict[str, str] = {}
        self.encoding: str | None = None
        self._offset = 0
        self._size = 0
        self._trailing = 0
        self.t0_us = 0
        self._last_state: codecs.CodecState | None = None

    def open(self) -> None:
        if self.topic is not None:
            raise InputError(f"{self.path}: a RAW file holds one event stream; --topic {self.topic} does not apply")
        try:
            with open(self.path, "rb") as fh:
                self.header, self._offset = read_header(fh)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot read ({exc.strerror})") from None
        self._size = self.path.stat().st_size
        enc, w, h = header_format(self.header)
        if not self.header:
            raise InputError(f"{self.path}: not a Prophesee RAW file (no '%' header)")
        if enc not in ("evt2", "evt3"):
            raise InputError(f"{self.path}: unsupported RAW event format {enc or 'unknown'!r} (EVT 2.0 and 3.0 are supported)")
        self.encoding = enc
        t0 = self.header.get("evperiscope_t0_us", "0")
        self.t0_us = int(t0) if t0.lstrip("-").isdigit() else 0  # written by our RawWriter
        word = 4 if enc == "evt2" else 2
        self._trailing = (self._size - self._offset) % word
        if w is None or h is None:
            w, h = self._scan_size()
            check_sensor_size(w, h, f"{self.path}: largest event address")
            warn(f"{self.path.name}: header has no sensor size; using {w}x{h} from the largest address")
        check_sensor_size(w, h, f"{self.path}: header")
        self.width, self.height = int(w), int(h)

    def _scan_size(self) -> tuple[int, int]:
        mx = my = 0
        for ev, _ in self._decode(0, 0):
            if ev.shape[0]:
                mx = max(mx, int(ev["x"].max()))
                my = max(my, int(ev["y"].max()))
        return mx + 1, my + 1

    def _decode(self, width, height, bar=None) -> Iterator[tuple[np.ndarray, codecs.CodecState]]:
        dec = codecs.get_decoder(self.encoding)
        state = None
        with open(self.path, "rb") as fh:
            fh.seek(self._offset)
            while True:
                block = fh.read(BLOCK_BYTES)
                if not block:
                    break
                if bar is not None:
                    bar.update(len(block))
                ev, state = dec(block, width, height, state)
                yield ev, state
        self._last_state = state

    def _raw_chunks(self, bar=None) -> Iterator[np.ndarray]:
        if self._trailing:
            msg = f"{self.path.name}: file ends in a partial word ({self._trailing} trailing bytes ignored); truncated?"
            if self.strict:
                raise InputError(msg)
            warn(msg)
        oob = 0
        t0 = self.t0_us
        for ev, state in self._decode(self.width, self.height, bar):
            d = state.n_out_of_bounds - oob
            if d:
                self.stats.out_of_bounds += d
                oob = state.n_out_of_bounds
            if ev.shape[0]:
                if t0:
                    ev["t"] += t0
                yield ev

    def chunks(self, t_start_us=None, t_end_us=None) -> Iterator[np.ndarray]:
        if self.encoding is None:
            self.open()
        yield from finish_stream(self._raw_chunks(), self, t_start_us, t_end_us)

    def info(self, progress_bar: bool = False) -> SourceInfo:
        if self.encoding is None:
            self.open()
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         encoding=self.encoding)
        scan_counts(inf, self, self._raw_chunks, self._size - self._offset, unit="B", enabled=progress_bar)
        st = self._last_state
        if st is not None:
            inf.n_triggers = st.n_triggers
            inf.extra["trigger_edges_rising"] = st.n_trigger_rising
            inf.extra["trigger_edges_falling"] = st.n_trigger_falling
        inf.extra["out_of_bounds"] = self.stats.out_of_bounds
        inf.extra["header"] = dict(self.header)
        return inf

    # ------------------------------------------------------------ quick_info
    def quick_info(self, head_bytes: int = BLOCK_BYTES, probe_bytes: int = PROBE_BYTES) -> SourceInfo:
        """Sensor size, time range and an estimated event count from the header and a few decoded spans.

        The header gives the sensor size; the first ``head_bytes`` of the payload (the reader's first
        block) are decoded for ``t_start_us`` (its earliest in-sensor event: exact for a time-sorted
        file) and the last ``probe_bytes`` for ``t_end_us`` (its latest event + 1). A decoder started
        mid-file knows the time only modulo its counter's period (EVT 3: 24 bits, 16.7 s; EVT 2: 34
        bits, 4.8 h): probes are decoded in between (bisecting) until no stretch between two decoded
        spans is expected to last over a quarter period (at the slower of the two spans' microseconds
        per byte), so the rollovers can be chained (see :meth:`_chain`). ``n_events`` = events per
        byte of the decoded spans x payload bytes (``exact`` False, ``n_on`` / ``n_off`` 0). Falls
        back to :meth:`info` (the full scan, with its warnings) for a file ending in a partial word
        (truncated), when a span holds no event, when more than ``MAX_PROBES`` probes would be
        needed, or when the chained time is inconsistent (a gap of half a period, time going back).
        """
        if self.encoding is None:
            self.open()
        try:
            quick = None if self._trailing else self._quick(max(4, int(head_bytes)), max(4, int(probe_bytes)))
        except (InputError, OSError, ValueError, IndexError):  # unreadable or corrupt spans: the scan decides
            quick = None
        if quick is None:
            info = self.info()
            why = "file ends in a partial word" if self._trailing else "spans not decodable consistently"
            info.extra.setdefault("quick", {"n_events": f"counted ({why})", "time_range": f"counted ({why})"})
            return info
        t0, t1, n_est, how = quick
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         encoding=self.encoding, t_start_us=t0 + self.t0_us, t_end_us=t1 + self.t0_us + 1,
                         n_events=n_est, exact=False)
        inf.extra["header"] = dict(self.header)
        inf.extra["quick"] = how
        return inf

    def _quick(self, head_bytes: int, probe_bytes: int) -> tuple[int, int, int, dict] | None:
        """(first t, last t (us, file clock), estimated events, how) or None when not decodable safely."""
        word = 4 if self.encoding == "evt2" else 2
        end = self._size - self._trailing
        payload = end - self._offset
        head = self._span(self._offset, self._offset + min(payload, head_bytes - head_bytes % word))
        if head is None:
            return None
        if head.stop >= end:  # the first block is the whole payload: every event was decoded
            return head.first, head.last, head.n, {"n_events": "counted (the first block is the whole file)",
                                                   "time_range": "earliest .. latest event + 1 (whole file decoded)"}
        tail = self._tail_span(max(head.stop, end - probe_bytes), end, word)
        spans = [head]
        plan = _ProbePlan(period=1 << (34 if self.encoding == "evt2" else 24), probe_bytes=probe_bytes, word=word)
        if tail is None or not self._chain(head, tail, plan, spans):
            return None
        n_dec, b_dec = sum(s.n for s in spans), sum(s.stop - s.start for s in spans)
        per_byte = n_dec / max(b_dec, 1)
        how = {"n_events": f"estimate: {payload / 1e6:.2f} MB of payload x {per_byte:.4f} events per byte "
                           f"({b_dec / 1e6:.2f} MB decoded: the first block, {len(spans) - 2} probe(s), the tail)",
               "time_range": "earliest event of the first block (exact when time-sorted) .. latest event of the "
                             f"last {tail.stop - tail.start} bytes + 1 (counter rollovers chained over "
                             f"{len(spans) - 2} probe(s))"}
        return head.first, tail.last, int(round(per_byte * payload)), how

    def _chain(self, a: _Span, b: _Span, plan: _ProbePlan, spans: list[_Span]) -> bool:
        """Put span ``b`` (times modulo the counter period) on span ``a``'s absolute clock.

        When the stretch between them is expected to last over a quarter period (bytes between x
        the slower span's us per byte), a probe of ``plan.probe_bytes`` is decoded in the middle
        and both halves chained in turn. ``b`` gets the fewest rollovers that put its first event
        no earlier than ``a``'s last (minus ``_BACK_TOLERANCE_US``). False (not safe) when probes
        run out, a probe holds no event, the gap is half a period or more, or time goes back.
        """
        gap_bytes = b.start - a.stop
        if gap_bytes * max(a.us_per_byte, b.us_per_byte) > plan.period // 4:
            if gap_bytes < 2 * plan.probe_bytes or plan.probes >= MAX_PROBES:
                return False
            plan.probes += 1
            mid = a.stop + (gap_bytes - plan.probe_bytes) // 2
            mid = self._offset + (mid - self._offset) // plan.word * plan.word
            m = self._span(mid, mid + plan.probe_bytes)
            return m is not None and self._chain(a, m, plan, spans) and self._chain(m, b, plan, spans)
        k = max(0, -((b.first - a.last + _BACK_TOLERANCE_US) // plan.period))
        b.first, b.last = b.first + k * plan.period, b.last + k * plan.period
        if b.first - a.last >= plan.period // 2 or b.last < a.last - _BACK_TOLERANCE_US:
            return False
        b.last = max(b.last, a.last)
        spans.append(b)
        return True

    def _tail_span(self, start: int, end: int, word: int) -> _Span | None:
        """:meth:`_span` of ``[start, end)``, grown backwards (x4, up to ``MAX_TAIL_BYTES``) until it holds an event."""
        start = self._offset + (start - self._offset) // word * word
        while True:
            got = self._span(start, end)
            if got is not None or start <= self._offset or end - start >= MAX_TAIL_BYTES:
                return got
            start = self._offset + max(0, (end - 4 * (end - start) - self._offset) // word * word)

    def _span(self, start: int, stop: int) -> _Span | None:
        """The in-sensor events of payload bytes ``[start, stop)``, decoded with a fresh codec state.

        Times (us) are those of a decoder started at ``start`` (EVT 2 / 3 events before the span's
        first time-high word are skipped); None when the span holds no event.
        """
        with open(self.path, "rb") as fh:
            fh.seek(start)
            buf = fh.read(stop - start)
        ev, _ = codecs.get_decoder(self.encoding)(buf, self.width, self.height, None)
        if ev.shape[0] == 0:
            return None
        return _Span(start, start + len(buf), int(ev["t"].min()), int(ev["t"].max()), int(ev.shape[0]))


@dataclass
class _Span:
    """A decoded byte span of the payload: ``[start, stop)`` (file offsets), its earliest / latest event t (us)."""

    start: int
    stop: int
    first: int
    last: int
    n: int

    @property
    def us_per_byte(self) -> float:
        return (self.last - self.first) / max(self.stop - self.start, 1)


@dataclass
class _ProbePlan:
    """What :meth:`RawEventSource._chain` needs: counter period (us), probe size and word size (bytes)."""

    period: int
    probe_bytes: int
    word: int
    probes: int = 0


def write_raw(path: str | Path, events: np.ndarray, width: int, height: int, evt: str = "3.0",
              header: dict[str, str] | None = None) -> None:
    """Write time-sorted events as a Prophesee RAW file (EVT 2.0 or 3.0).

    Any times (negative, epoch) read back exactly: EVT 3 stores them from the start
    of the 2^24 us counter period holding the first event and writes every counter
    rollover (any gap); EVT 2 stores them as they are when they fit its 34-bit
    counter, else from the first event, and refuses a span over 2^34 us (4.8 h).
    A time offset not 0 is recorded as ``% evperiscope_t0_us``, which our reader adds back.
    Meant for tests and small exports: the whole array is encoded at once.
    """
    enc = {"2.0": "evt2", "2": "evt2", "3.0": "evt3", "3": "evt3"}.get(str(evt))
    if enc is None:
        raise InputError(f"unsupported EVT version {evt!r} (2.0 or 3.0)")
    ev = np.asarray(events, dtype=EVENT_DTYPE)
    header = dict(header or {})
    if ev.shape[0]:
        t_first, t_last = int(ev["t"][0]), int(ev["t"][-1])
        if enc == "evt3":
            t0 = t_first >> 24 << 24  # keeps the sensor clock's phase
        else:
            t0 = 0 if 0 <= t_first and t_last < 1 << 34 else t_first
        if t0:
            ev = ev.copy()
            ev["t"] -= t0
            header["evperiscope_t0_us"] = str(t0)
    payload = codecs.encode(enc, ev)
    with open(path, "wb") as fh:
        fh.write(_raw_header(enc, width, height, header))
        fh.write(payload)


def _raw_header(enc: str, width: int, height: int, header: dict | None = None) -> bytes:
    """The ``%`` header of a RAW file of encoding ``enc`` (evt2 / evt3), with the extra ``header`` lines."""
    lines = [f"% evt {'2.0' if enc == 'evt2' else '3.0'}",
             f"% format {'EVT2' if enc == 'evt2' else 'EVT3'};height={int(height)};width={int(width)}",
             f"% geometry {int(width)}x{int(height)}",
             "% integrator_name EVPeriscope"]
    for k, v in (header or {}).items():
        lines.append(f"% {k} {v}")
    lines.append("% end")
    return ("\n".join(lines) + "\n").encode("latin-1")


class RawWriter:
    """Streaming Prophesee RAW (EVT 3.0) writer.

    Times are stored relative to the first event (``% evperiscope_t0_us`` in the
    header, which our reader adds back); every rollover of the 24-bit microsecond
    counter is written, also between two ``write`` calls, so any gap reads back
    exactly. Events must be time-sorted across calls (InputError otherwise).
    """

    def __init__(self, path: str | Path, width: int, height: int) -> None:
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self.t0: int | None = None
        self.n = 0
        self._fh = None
        self._last_us: int | None = None  # sensor time of the last event written

    def __enter__(self):
        self._fh = open(self.path, "wb")
        return self

    def write(self, events: np.ndarray) -> None:
        if events.shape[0] == 0:
            return
        if self.t0 is None:
            self.t0 = int(events["t"][0])
            self._fh.write(_raw_header("evt3", self.width, self.height, {"evperiscope_t0_us": self.t0}))
        ev = events.copy()
        ev["t"] -= self.t0
        if self._last_us is not None and int(ev["t"][0]) < self._last_us:
            raise InputError(f"RAW writer needs time-sorted events: t = {int(events['t'][0])} us comes after "
                             f"{self._last_us + self.t0} us")
        self._fh.write(codecs.encode_evt3(ev, prev_sensor_us=self._last_us))
        self._last_us = int(ev["t"][-1])
        self.n += ev.shape[0]

    def __exit__(self, *exc) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
