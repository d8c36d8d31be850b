"""HDF5 events in the layout of the original system's offline tool.

Layout: a group ``events`` holding the 1-D datasets ``x``, ``y`` (uint16),
``t`` (int64 microseconds), ``p`` (int8, 1 ON / 0 OFF), with integer
attributes ``width`` and ``height`` on the group. The reader also accepts the
datasets at the file root, polarity stored as bool or as -1/+1, and ``ts`` /
``timestamps`` / ``polarity`` as dataset names.

:class:`Hdf5EventSource` reads by slices of ``chunk_events`` (and finds a
start time by bisection on ``t``), so memory stays bounded.
:class:`Hdf5Writer` appends to chunked, resizable datasets.

A truncated file is opened through a zero-padded view; the events whose data
chunks lie wholly inside the file are returned with a warning (when HDF5's
own metadata was cut off the file is reported as unreadable).
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..events import EVENT_DTYPE, check_sensor_size, clip_to_sensor
from ._stream import finish_stream, scan_counts, warn
from .source import EventSource, SourceInfo

_NAMES = {"x": ("x",), "y": ("y",), "t": ("t", "ts", "timestamps", "timestamp"), "p": ("p", "polarity", "pol")}
H5_CHUNK = 1 << 16


class _ZeroPadded(io.RawIOBase):
    """A read-only file view that pretends to be ``fake_size`` bytes long (zeros past the real end)."""

    def __init__(self, path: Path, fake_size: int) -> None:
        super().__init__()
        self._f = open(path, "rb")
        self.real_size = os.path.getsize(path)
        self._fake = int(fake_size)
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, off: int, whence: int = 0) -> int:
        self._pos = off if whence == 0 else (self._pos + off if whence == 1 else self._fake + off)
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, b) -> int:
        n = len(b)
        self._f.seek(self._pos)
        data = self._f.read(n)
        m = len(data)
        b[:m] = data
        if m < n:
            b[m:n] = bytes(n - m)
        self._pos += n
        return n

    def close(self) -> None:
        self._f.close()
        super().close()


def _stored_eof(path: Path) -> int | None:
    """The end-of-file address HDF5's superblock claims (versions 0-3), or None."""
    with open(path, "rb") as fh:
        head = fh.read(96)
    if not head.startswith(b"\x89HDF\r\n\x1a\n"):
        return None
    ver = head[8]
    if ver in (0, 1):
        size_off = head[13]
        base = 24 + (4 if ver == 1 else 0)
        pos = base + 2 * size_off  # after the base address and the free-space address
        return int.from_bytes(head[pos: pos + size_off], "little")
    if ver in (2, 3):
        size_off = head[9]
        pos = 12 + 2 * size_off  # base address, superblock extension address
        return int.from_bytes(head[pos: pos + size_off], "little")
    return None


class Hdf5EventSource(EventSource):
    """Reader of the original tool's HDF5 layout (see the module doc)."""

    format = "hdf5"

    def __init__(self, path, topic=None, strict=False, **kw) -> None:
        super().__init__(path, topic=topic, strict=strict, **kw)
        self._f = None
        self._fo = None
        self._ds: dict[str, object] = {}
        self.n_rows = 0
        self.truncated = False

    # ------------------------------------------------------------ open / close
    def open(self) -> None:
        import h5py

        try:
            self._f = h5py.File(self.path, "r")
        except OSError as exc:
            msg = str(exc)
            if "truncated file" not in msg:
                raise InputError(f"{self.path}: not a readable HDF5 file ({msg.split('(')[-1].rstrip(')')})") from None
            self._open_truncated()
        self._find_datasets()

    def _open_truncated(self) -> None:
        import h5py

        eof = _stored_eof(self.path)
        real = self.path.stat().st_size
        if eof is None or eof <= real:
            raise InputError(f"{self.path}: truncated HDF5 file that cannot be recovered")
        msg = f"{self.path.name}: HDF5 file is truncated ({real} of {eof} bytes)"
        if self.strict:
            raise InputError(msg)
        self._fo = _ZeroPadded(self.path, eof)
        try:
            self._f = h5py.File(self._fo, "r")
        except OSError:
            self._fo.close()
            raise InputError(f"{msg}; its metadata is lost, nothing can be recovered") from None
        self.truncated = True
        self._trunc_msg = msg

    def _find_datasets(self) -> None:
        import h5py

        f = self._f
        try:
            if self.topic is not None:  # --topic names the group holding the datasets
                name = self.topic.strip("/") or "/"
                if name not in f or not isinstance(f[name], h5py.Group):
                    groups = [k for k in f if isinstance(f[k], h5py.Group)]
                    raise InputError(f"{self.path}: no group {self.topic!r} (groups: {', '.join(groups) or 'none'})")
                g = f[name]
            else:
                g = f["events"] if "events" in f and isinstance(f["events"], h5py.Group) else f
            ds = {}
            for key, names in _NAMES.items():
                for n in names:
                    if n in g and isinstance(g[n], h5py.Dataset):
                        ds[key] = g[n]
                        break
            missing = [k for k in "xytp" if k not in ds]
            if missing:
                raise InputError(f"{self.path}: no event datasets {', '.join(missing)} in group "
                                 f"'{g.name}' (expected events/x, events/y, events/t, events/p)")
            for key, d in ds.items():
                self._check_dataset(key, d)
            n = min(int(d.shape[0]) for d in ds.values())
            if len({int(d.shape[0]) for d in ds.values()}) > 1:
                warn(f"{self.path.name}: event datasets differ in length; using the shortest ({n})")
            if self.truncated:
                total = n
                n = min(n, *(self._valid_rows(d) for d in ds.values()))
                warn(f"{self._trunc_msg}; reading the {n} events stored before the cut "
                     f"({total - n} of {total} lost)")
            self._ds = ds
            self.n_rows = n
            w = g.attrs.get("width", f.attrs.get("width"))
            h = g.attrs.get("height", f.attrs.get("height"))
        except (KeyError, OSError, RuntimeError) as exc:
            raise InputError(f"{self.path}: unreadable HDF5 structure ({str(exc).split('(')[-1].rstrip(')')})") from None
        if w is None or h is None:
            w, h = self._scan_size()
            check_sensor_size(w, h, f"{self.path}: largest event address")
            warn(f"{self.path.name}: no width/height attributes; using {w}x{h} from the largest address")
        self.width, self.height = self._size_attr(w, "width"), self._size_attr(h, "height")
        check_sensor_size(self.width, self.height, f"{self.path}: width/height attributes")

    def _size_attr(self, v, name: str) -> int:
        """A ``width`` / ``height`` attribute as a non-negative integer (one clear error otherwise)."""
        a = np.asarray(v)
        if a.size != 1 or a.dtype.kind not in "iuf" or not np.isfinite(a).all() or float(a.ravel()[0]) % 1:
            raise InputError(f"{self.path}: attribute {name} must be one integer, got {v!r}")
        return int(a.ravel()[0])

    def _check_dataset(self, key: str, d) -> None:
        """Refuse an event dataset that is not a 1-D array of numbers before reading from it."""
        if d.ndim != 1 or d.dtype.kind not in "biuf":
            raise InputError(f"{self.path}: dataset {d.name} must be a 1-D numeric array, got "
                             f"{d.dtype} of shape {d.shape}")

    def _valid_rows(self, d) -> int:
        """Rows of dataset ``d`` whose bytes lie inside the real (truncated) file."""
        real = self._fo.real_size
        item = d.dtype.itemsize
        off = d.id.get_offset()
        if off is not None:  # contiguous
            return max(0, min(int(d.shape[0]), (real - off) // item))
        if d.chunks is None:
            return 0
        rows = 0
        for i in range(d.id.get_num_chunks()):
            c = d.id.get_chunk_info(i)
            if c.byte_offset + c.size > real:
                break
            rows = c.chunk_offset[0] + d.chunks[0]
        return min(rows, int(d.shape[0]))

    def _scan_size(self) -> tuple[int, int]:
        mx = my = 0
        for i in range(0, self.n_rows, self.chunk_events):
            j = min(self.n_rows, i + self.chunk_events)
            mx = max(mx, int(self._rows("x", i, j).max(initial=0)))
            my = max(my, int(self._rows("y", i, j).max(initial=0)))
        return mx + 1, my + 1

    def _rows(self, key: str, i: int, j: int | None = None) -> np.ndarray:
        """Rows ``[i, j)`` (or row ``i``) of one event dataset; HDF5's own read errors become InputError."""
        d = self._ds[key]
        try:
            return d[i] if j is None else d[i:j]
        except (OSError, RuntimeError, ValueError, TypeError) as exc:
            detail = str(exc).split("(")[-1].rstrip(")") or type(exc).__name__
            raise InputError(f"{self.path}: damaged HDF5 data in {d.name} near row {i} ({detail})") from None

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        if self._fo is not None:
            self._fo.close()
            self._fo = None

    # ------------------------------------------------------------ reading
    def _read(self, i: int, j: int) -> np.ndarray:
        ev = np.empty(j - i, dtype=EVENT_DTYPE)
        ev["x"] = self._rows("x", i, j)
        ev["y"] = self._rows("y", i, j)
        ev["t"] = self._rows("t", i, j)
        p = self._rows("p", i, j)
        ev["p"] = p > 0
        return ev

    def _bisect(self, t_us: int) -> int:
        """First row with t >= t_us, assuming t is (mostly) sorted."""
        lo, hi = 0, self.n_rows
        while hi - lo > 4096:
            mid = (lo + hi) // 2
            if int(self._rows("t", mid)) < t_us:
                lo = mid
            else:
                hi = mid
        block = self._rows("t", lo, hi)
        return lo + int(np.searchsorted(block, t_us, side="left"))

    def _raw_chunks(self, start_row: int = 0, bar=None) -> Iterator[np.ndarray]:
        step = self.chunk_events
        for i in range(start_row, self.n_rows, step):
            j = min(self.n_rows, i + step)
            ev = self._read(i, j)
            if bar is not None:
                bar.update(j - i)
            ev = clip_to_sensor(ev, self.width, self.height, self.stats)
            if ev.shape[0]:
                yield ev

    def _require_open(self) -> None:
        if self._f is None:
            self.open()

    def chunks(self, t_start_us=None, t_end_us=None) -> Iterator[np.ndarray]:
        self._require_open()
        start = 0
        if t_start_us is not None and self.n_rows:
            # back off by the reorder buffer so late-sorted events are not lost
            start = self._bisect(int(t_start_us) - self.reorder_buffer_us)
        yield from finish_stream(self._raw_chunks(start), self, t_start_us, t_end_us)

    def info(self, progress_bar: bool = False) -> SourceInfo:
        self._require_open()
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height)
        scan_counts(inf, self, lambda bar: self._raw_chunks(0, bar), self.n_rows, enabled=progress_bar)
        inf.extra["rows"] = self.n_rows
        inf.extra["out_of_bounds"] = self.stats.out_of_bounds
        if self.truncated:
            inf.warnings.append("file is truncated; counts cover the events before the cut")
        return inf

    def quick_info(self, edge_rows: int = 4096) -> SourceInfo:
        """Sensor size, time range and event count from the datasets' lengths and end rows.

        ``n_events`` is the datasets' row count (after a cut, the rows stored before it), the
        time range is the earliest in-sensor ``t`` (us) of the first ``edge_rows`` rows .. the
        latest of the last ``edge_rows`` + 1: the same as :meth:`info` for a time-sorted file.
        Only those rows are read. ``exact`` is False: ``n_on`` / ``n_off`` are 0 (not counted)
        and events outside the sensor are not subtracted from ``n_events``. A file whose end
        rows hold no event inside the sensor gets :meth:`info`, the full scan.
        """
        self._require_open()
        k = max(1, int(edge_rows))
        t0 = self._edge_time(0, min(self.n_rows, k), min)
        t1 = self._edge_time(max(0, self.n_rows - k), self.n_rows, max)
        if t0 is None or t1 is None:
            info = self.info()
            info.extra.setdefault("quick", {"n_events": "counted (no event inside the sensor at the ends)",
                                            "time_range": "counted (no event inside the sensor at the ends)"})
            return info
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         t_start_us=t0, t_end_us=t1 + 1, n_events=self.n_rows, exact=False)
        inf.extra["rows"] = self.n_rows
        inf.extra["quick"] = {
            "n_events": "rows of the event datasets (exact unless events lie outside the sensor)",
            "time_range": f"earliest t of the first {k} rows .. latest t of the last {k} rows + 1 "
                          "(events inside the sensor; exact for a time-sorted file)"}
        if self.truncated:
            inf.warnings.append("file is truncated; counts cover the events before the cut")
        return inf

    def _edge_time(self, i: int, j: int, pick) -> int | None:
        """``pick`` (min / max) of ``t`` (us) over the in-sensor events of rows ``[i, j)``; None if there are none."""
        if j <= i:
            return None
        ev = self._read(i, j)
        ev = ev[(ev["x"] < self.width) & (ev["y"] < self.height)]
        return int(pick(ev["t"])) if ev.shape[0] else None


class Hdf5Writer:
    """Append events to an HDF5 file in the original tool's layout (context manager).

    ``Hdf5Writer(path, width, height)``; ``.write(events)`` appends a chunk;
    datasets are chunked (``H5_CHUNK`` rows) and resizable; ``compression``
    may be ``None`` (default, fastest, readable everywhere) or ``"gzip"`` / ``"lzf"``.
    """

    def __init__(self, path: str | Path, width: int, height: int, compression: str | None = None) -> None:
        self.path = Path(path)
        self.width = int(width)
        self.height = int(height)
        self.compression = compression
        self.n = 0
        self._f = None
        self._pending: list[np.ndarray] = []
        self._n_pending = 0

    def __enter__(self):
        import h5py

        try:
            # no chunk cache: each chunk reaches the file in write order
            self._f = h5py.File(self.path, "w", rdcc_nbytes=0)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot create HDF5 file ({exc})") from None
        g = self._f.create_group("events")
        g.attrs["width"] = np.int64(self.width)
        g.attrs["height"] = np.int64(self.height)
        self._d = {}
        for k, dt in (("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")):
            self._d[k] = g.create_dataset(k, shape=(0,), maxshape=(None,), dtype=dt, chunks=(H5_CHUNK,),
                                          compression=self.compression)
        return self

    def write(self, events: np.ndarray) -> None:
        """Append events; whole chunks are written as soon as they fill (x, y, t, p interleaved,
        so a file cut short still holds the complete chunks before the cut)."""
        if events.shape[0] == 0:
            return
        self._pending.append(np.asarray(events, dtype=EVENT_DTYPE))
        self._n_pending += int(events.shape[0])
        if self._n_pending >= H5_CHUNK:
            buf = np.concatenate(self._pending)
            k = (buf.shape[0] // H5_CHUNK) * H5_CHUNK
            self._put(buf[:k])
            self._pending = [buf[k:]] if k < buf.shape[0] else []
            self._n_pending = buf.shape[0] - k

    def _put(self, ev: np.ndarray) -> None:
        m = int(ev.shape[0])
        for d in self._d.values():
            d.resize((self.n + m,))
        for i in range(0, m, H5_CHUNK):
            j = min(m, i + H5_CHUNK)
            for k, d in self._d.items():
                d[self.n + i:self.n + j] = ev[k][i:j]
        self.n += m

    def flush(self) -> None:
        if self._n_pending:
            self._put(np.concatenate(self._pending))
            self._pending, self._n_pending = [], 0
        self._f.flush()

    def __exit__(self, *exc) -> None:
        if self._f is not None:
            try:
                self.flush()
            finally:
                self._f.close()
                self._f = None


def write_hdf5(path: str | Path, events: np.ndarray, width: int, height: int, compression: str | None = None) -> None:
    """Write one event array in the original tool's layout."""
    with Hdf5Writer(path, width, height, compression) as w:
        w.write(events)
