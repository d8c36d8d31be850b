"""Event payload codecs: Prophesee EVT 2.0 / EVT 3.0 and ros-event-camera's encodings.

Every decoder has the same shape::

    events, state = decode_<enc>(buf, width, height, state=None, time_base_ns=None)

``buf`` is ``bytes`` / ``memoryview`` / a uint8 (or matching word) numpy
array; ``events`` is an :data:`~evperiscope.events.EVENT_DTYPE` array in
stream order; ``state`` is a :class:`CodecState` to pass to the next call so
that decoding continues across packets (EVT 3 time high bits and rollovers,
the current row / column of vector words, the trigger count). Events outside
``[0, width) x [0, height)`` are dropped and counted in
``state.n_out_of_bounds`` (``width`` / ``height`` of 0 or None disable the
check). External trigger words are counted in ``state.n_triggers`` and never
yielded as events.

Time units
----------
``t`` is int64 microseconds: ``t_us = (time_base_ns + sensor_ns) // 1000``.
``time_base_ns`` is ``event_camera_msgs/EventPacket.time_base`` (nanoseconds;
pass it per packet, or set ``state.time_base_ns``; 0 for Prophesee RAW files).
The sensor time decoded from the payload is

* ``evt3``: 24-bit microsecond counter (TIME_HIGH 12 bits << 12 | TIME_LOW 12
  bits) extended by rollover bits kept in the state, so ``sensor_ns =
  sensor_us * 1000``. The ``libcaer``/``metavision`` drivers send
  ``time_base = 0`` for evt3: the result is then the camera's own clock (a
  ROS reader maps it to the header stamps).
* ``evt2``: 34-bit microsecond counter (TIME_HIGH 28 bits << 6 | 6 bits).
* ``libcaer_cmp``: microseconds relative to ``time_base`` (TIME_HIGH 12 bits
  << 12 | TIME_LOW 12 bits, both reset at the start of every packet; the
  driver puts the packet's epoch time in ``time_base``).
* ``libcaer``: 8 bytes per event, ``uint32 data`` (bit 0 valid, bit 1 polarity,
  y = bits 2..16, x = bits 17..31) + ``int32`` microseconds relative to
  ``time_base`` (a rollover of the 31-bit counter inside a packet adds 2^31 us).
* ``mono``: one little-endian uint64 per event: bits 0..31 nanoseconds relative
  to ``time_base``, x = bits 32..47, y = bits 48..62, polarity = bit 63.

The layouts follow ros-event-camera's ``event_camera_codecs`` and Prophesee's
format documentation; the code is our own. The stateful word streams (evt2,
evt3, libcaer_cmp) are decoded by numba kernels (``@njit(cache=True)``);
libcaer and mono are plain numpy.

Encoders (``encode_evt2``, ``encode_evt3``, ``encode_libcaer_cmp``,
``encode_libcaer``, ``encode_mono``) produce payloads the decoders (and the
reference decoders) read back exactly; tests and bag writers use them.

Modules: :mod:`.state` (the carried state, word views), :mod:`.evt` (EVT 3.0 and
2.0), :mod:`.libcaer` (libcaer_cmp, libcaer, mono); this package dispatches by name.
"""

from __future__ import annotations

import numpy as np

from ...errors import InputError
from .evt import decode_evt2, decode_evt3, encode_evt2, encode_evt3
from .libcaer import decode_libcaer, decode_libcaer_cmp, decode_mono, encode_libcaer, encode_libcaer_cmp, encode_mono
from .state import TRIGGER_DTYPE, CodecState

ENCODINGS = ("evt3", "evt2", "libcaer_cmp", "libcaer", "mono")

# ====================================================================== dispatch

DECODERS = {
    "evt3": decode_evt3,
    "evt2": decode_evt2,
    "libcaer_cmp": decode_libcaer_cmp,
    "libcaer": decode_libcaer,
    "mono": decode_mono,
}
ENCODERS = {
    "evt3": encode_evt3,
    "evt2": encode_evt2,
    "libcaer_cmp": encode_libcaer_cmp,
    "libcaer": encode_libcaer,
    "mono": encode_mono,
}


def get_decoder(encoding: str):
    """The decoder of an EventPacket ``encoding`` string; InputError when unknown."""
    try:
        return DECODERS[encoding]
    except KeyError:
        raise InputError(f"unsupported event encoding {encoding!r} (supported: {', '.join(DECODERS)})") from None


def decode(encoding: str, buf, width, height, state: CodecState | None = None, time_base_ns: int | None = None):
    """Decode ``buf`` with the decoder of ``encoding`` (see :func:`get_decoder`)."""
    return get_decoder(encoding)(buf, width, height, state, time_base_ns)


def encode(encoding: str, events: np.ndarray, time_base_ns: int = 0) -> bytes:
    """Encode events in ``encoding`` (the inverse of :func:`decode`)."""
    try:
        fn = ENCODERS[encoding]
    except KeyError:
        raise InputError(f"unsupported event encoding {encoding!r} (supported: {', '.join(ENCODERS)})") from None
    return fn(events, time_base_ns)


__all__ = [
    "CodecState", "TRIGGER_DTYPE", "ENCODINGS", "DECODERS", "ENCODERS", "get_decoder", "decode", "encode",
    "decode_evt3", "decode_evt2", "decode_libcaer_cmp", "decode_libcaer", "decode_mono",
    "encode_evt3", "encode_evt2", "encode_libcaer_cmp", "encode_libcaer", "encode_mono",
]
