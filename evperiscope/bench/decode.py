"""EventArray CDR decode and encode throughput, and the MCAP reader's, in events/s (``bench io``)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..events import empty_events
from ..io import cdr
from ..io.ros2 import McapEventSource, McapWriter


def _best(fn, repeats: int) -> float:
    dt = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        dt.append(time.perf_counter() - t0)
    return min(dt)


def _mcap_rates(ev: np.ndarray, t: np.ndarray, repeats: int) -> list[tuple[str, float]]:
    """Whole MCAP files (1 ms packets, zstd) read by McapEventSource, with and without its reader thread,
    and its ``info()`` scan, at 1 and 10 Mev/s."""
    n_events = ev.shape[0]
    out = []
    with tempfile.TemporaryDirectory() as d:
        for rate_mev in (1, 10):
            p = Path(d) / f"bench{rate_mev}.mcap"
            ev["t"] = t[0] + np.arange(n_events, dtype=np.int64) // rate_mev  # rate_mev events per us
            with McapWriter(p) as w:
                for k in range(0, n_events, 1000 * rate_mev):  # 1 ms packets
                    w.write_events("/dvs/events", ev[k:k + 1000 * rate_mev], 640, 480)

            def read_all(p=p, thread=True):
                with McapEventSource(p, prefetch=thread) as src:
                    for _ in src.chunks():
                        pass

            def info(p=p):
                with McapEventSource(p) as src:
                    src.info()
            out.append((f"McapEventSource EventArray, {rate_mev} Mev/s in 1 ms packets (zstd, reorder)",
                        n_events / _best(read_all, repeats)))
            out.append((f"McapEventSource EventArray, {rate_mev} Mev/s, no reader thread",
                        n_events / _best(lambda: read_all(thread=False), repeats)))
            out.append((f"McapEventSource.info() scan, {rate_mev} Mev/s", n_events / _best(info, repeats)))
    return out


def bench_decode(n_events: int = 1_000_000, repeats: int = 3, seed: int = 0) -> list[tuple[str, float]]:
    """Measured EventArray CDR decode (and encode) throughput, events/s.

    Returns ``[(format, events_per_s), ...]``: the compiled CDR decoder on
    one message of ``n_events`` (best of ``repeats``), alone and with the
    sensor clip in the same pass (what the reader runs), on 1000-event
    messages, the encoder, and whole MCAP files read by
    :class:`~evperiscope.io.ros2.McapEventSource` (1 ms packets, zstd,
    reorder buffer; with and without the background thread) and its
    ``info()`` scan.
    """
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, n_events * 2, n_events)).astype(np.int64) + 1_700_000_000_000_000
    ev = empty_events(n_events)
    ev["x"] = rng.integers(0, 640, n_events)
    ev["y"] = rng.integers(0, 480, n_events)
    ev["t"] = t
    ev["p"] = rng.integers(0, 2, n_events)

    def best(fn) -> float:
        return _best(fn, repeats)

    data = cdr.encode_event_array(ev, 640, 480)
    out = [("EventArray CDR decode, one message (numba pass over the bytes)", n_events / best(lambda: cdr.decode_event_array(data)))]
    layout = cdr._event_array_layout(data)
    dst = empty_events(n_events)
    dst_u8 = dst.view(np.uint8)
    out.append(("EventArray CDR decode + sensor clip, one pass (the reader's kernel)",
                n_events / best(lambda: cdr.decode_event_array_clipped(data, layout, dst, 0, 640, 480, dst_u8))))
    small = [cdr.encode_event_array(ev[k:k + 1000], 640, 480) for k in range(0, n_events, 1000)]

    def decode_small():
        for m in small:
            cdr.decode_event_array(m)
    out.append(("EventArray CDR decode, 1000-event messages", n_events / best(decode_small)))
    out.append(("EventArray CDR encode, one message", n_events / best(lambda: cdr.encode_event_array(ev, 640, 480))))
    out += _mcap_rates(ev, t, repeats)
    return out
