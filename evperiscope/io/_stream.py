"""Shared streaming tail of the file readers: reorder, time range, bounded chunks, warnings."""

from __future__ import annotations

import queue
import threading
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from itertools import chain

import numpy as np

from ..errors import DataWarning
from ..events import StreamStats, reorder

_T_MIN = np.iinfo(np.int64).min


def finish_stream(raw: Iterable[np.ndarray], source, t_start_us: int | None, t_end_us: int | None) -> Iterator[np.ndarray]:
    """Repair order (bounded buffer), cut to ``[t_start_us, t_end_us)``, split to ``chunk_events``.

    Counts go to a fresh ``source.stats`` (the reader's raw chunks add their
    out-of-sensor drops to it as they are read); its warnings are emitted once the stream ends
    (also when the consumer stops early).
    """
    source.stats = stats = StreamStats()  # counts of this pass only
    limit = max(1, int(source.chunk_events))
    try:
        yield from cut_range(reorder(raw, max(0, int(source.reorder_buffer_us)), stats), t_start_us, t_end_us, limit)
    finally:
        stats.warn(source.path.name)


def scan_counts(inf, source, raw_chunks: Callable, total: int | None, unit: str = "ev",
                enabled: bool = False) -> None:
    """Count the events of ``raw_chunks(bar)``, streamed through :func:`finish_stream`, into the
    :class:`~evperiscope.io.source.SourceInfo` ``inf`` (events, ON / OFF, time range), with a progress
    bar of ``total`` ``unit`` when ``enabled``."""
    with progress(total, source.path.name, unit=unit, enabled=enabled) as bar:
        for ch in finish_stream(raw_chunks(bar), source, None, None):
            if ch.shape[0] == 0:
                continue
            n_on = int(np.count_nonzero(ch["p"] > 0))
            inf.n_events += ch.shape[0]
            inf.n_on += n_on
            inf.n_off += ch.shape[0] - n_on
            t0, t1 = int(ch["t"][0]), int(ch["t"][-1]) + 1
            inf.t_start_us = t0 if inf.t_start_us is None else min(inf.t_start_us, t0)
            inf.t_end_us = t1 if inf.t_end_us is None else max(inf.t_end_us, t1)


def cut_chunk(ch: np.ndarray, t_start_us: int | None, t_end_us: int | None) -> tuple[np.ndarray, bool]:
    """The events of the time-sorted chunk ``ch`` in ``[t_start_us, t_end_us)`` (None: unbounded), and
    whether ``ch`` reaches ``t_end_us`` (the stream ends with it)."""
    t = ch["t"]
    if t_start_us is not None and t[0] < t_start_us:
        ch = ch[int(np.searchsorted(t, t_start_us, side="left")):]
        t = ch["t"]
    if t_end_us is not None and t.shape[0] and t[-1] >= t_end_us:
        return ch[: int(np.searchsorted(t, t_end_us, side="left"))], True
    return ch, False


def cut_range(chunks: Iterable[np.ndarray], t_start_us: int | None, t_end_us: int | None,
              limit: int) -> Iterator[np.ndarray]:
    """The events of time-sorted ``chunks`` in ``[t_start_us, t_end_us)``, in pieces of at most ``limit``;
    stops after the first chunk reaching ``t_end_us``."""
    for ch in chunks:
        ch, end = cut_chunk(ch, t_start_us, t_end_us)
        for i in range(0, ch.shape[0], limit):
            yield ch[i:i + limit]
        if end:
            return


def reorder_flagged(batches: Iterable[tuple[np.ndarray, bool]], buffer_us: int,
                    stats: StreamStats) -> Iterator[np.ndarray]:
    """:func:`evperiscope.events.reorder` of ``(chunk, chunk_is_sorted)`` pairs, without copying sorted input.

    Same events and the same counts as ``reorder`` over the chunks; while the
    stream is in order (each chunk sorted, as its flag says, and starting no
    earlier than the previous one ended) the last ``buffer_us`` are held as
    views and everything older is passed on as views too (``reorder``
    concatenates the held tail with every chunk). At the first disorder the
    held tail and the rest of the stream go through ``reorder``, events older
    than what was already passed on being dropped and counted as it would.
    The chunks must not be reused by their producer (they are held as views).
    """
    it = iter(batches)
    held: deque[np.ndarray] = deque()  # sorted views, in order, all >= released
    newest = _T_MIN
    released = _T_MIN  # everything < this has been yielded
    for chunk, is_sorted in it:
        if chunk.shape[0] == 0:
            continue
        t = chunk["t"]
        if not is_sorted or int(t[0]) < newest:
            rest = chain([chunk], (c for c, _ in it))
            yield from reorder(chain(list(held), _drop_late(rest, released, stats)), buffer_us, stats)
            return
        newest = int(t[-1])
        held.append(chunk)
        cut = newest - buffer_us
        if int(held[0]["t"][0]) < cut:
            released = cut
            while held:
                h = held[0]
                if int(h["t"][-1]) < cut:
                    yield held.popleft()
                    continue
                k = int(np.searchsorted(h["t"], cut, side="left"))
                if k:
                    yield h[:k]
                    held[0] = h[k:]
                break
    while held:
        yield held.popleft()


def _drop_late(chunks: Iterable[np.ndarray], released: int, stats: StreamStats) -> Iterator[np.ndarray]:
    """Drop (and count as ``dropped_late``) events older than ``released`` (already passed on)."""
    for c in chunks:
        if released != _T_MIN and c.shape[0]:
            late = c["t"] < released
            n_late = int(np.count_nonzero(late))
            if n_late:
                stats.dropped_late += n_late
                c = c[~late]
        yield c


def prefetch(make: Callable[[], Iterator], depth: int = 2, name: str = "evperiscope-reader") -> Iterator:
    """The items of the iterator ``make()`` built and drained in a background thread, ``depth`` ahead.

    For readers whose work releases the GIL (zstd, compiled decoding): the
    decoding of the next items overlaps with whatever the consumer does. An
    exception of the producer is raised in the consumer; closing this
    generator (or the consumer stopping early) stops and joins the thread,
    which closes the producer's iterator.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            gen = make()
            try:
                for item in gen:
                    if not put((0, item)):
                        return
            finally:
                close = getattr(gen, "close", None)
                if close is not None:
                    close()
            put((1, None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, raised there
            put((2, exc))

    th = threading.Thread(target=work, name=name, daemon=True)
    th.start()
    try:
        while True:
            kind, item = q.get()
            if kind == 0:
                yield item
            elif kind == 1:
                return
            else:
                raise item
    finally:
        stop.set()
        th.join()


def warn(msg: str) -> None:
    warnings.warn(msg, DataWarning, stacklevel=3)


def progress(total: int | None, desc: str, unit: str = "B", enabled: bool = True):
    """A tqdm bar on stderr (disabled when not wanted); always usable as a context manager."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, unit_scale=True, leave=False, disable=not enabled,
                dynamic_ncols=True, mininterval=0.5)
