"""Seeded mutations of a recording's bytes, generic and format-aware.

``mutate(data, fmt, case_seed)`` picks one mutation kind and its parameters
from ``numpy.random.default_rng([case_seed, crc32(fmt)])``, so a (format,
case seed) pair names one mutated file. Kinds:

* ``byte``: 1-16 bytes set to random values; ``bit``: 1-16 bits flipped;
* ``truncate``: the file cut at a random length;
* ``zero``: a block of 1-4096 bytes zeroed; ``append``: 1-8192 random bytes added;
* ``int``: a 1/2/4/8-byte little-endian word overwritten by an extreme value;
* ``length``: a record's length or size field (MCAP records, ROS 1 record
  headers and fields, AEDAT4 header and packet sizes; elsewhere an ``int``)
  set to an extreme or off-by-some value;
* ``text``: a header text edited (a RAW ``%`` line's value, else a number or a
  character of a printable run: schemas, XML, connection headers).

Half of the positions fall in the first 4 KiB, where the headers are.
"""

from __future__ import annotations

import re
import struct
import zlib

import numpy as np

KINDS = ("byte", "bit", "truncate", "zero", "append", "int", "length", "text")
HEAD = 4096
_WIDTHS = {1: "<B", 2: "<H", 4: "<I", 8: "<Q"}
_TEXT_VALUES = (b"0", b"-1", b"1", b"65535", b"65536", b"20000", b"4294967295", b"18446744073709551616",
                b"99999999999999999999", b"1e9", b"nan", b"inf", b"-0", b"abc", b"", b"0x10", b"3.5")


def _pos(rng, n: int) -> int:
    """A byte position: half the time within the header region."""
    if n <= 1:
        return 0
    top = min(n, HEAD) if rng.random() < 0.5 else n
    return int(rng.integers(0, top))


def _extreme(rng, width: int, current: int | None = None) -> int:
    top = (1 << (8 * width)) - 1
    vals = [0, 1, top, top - 1, top >> 1, (top >> 1) + 1, int(rng.integers(0, min(top, 1 << 62) + 1))]
    if current is not None:
        vals += [current + 1, max(0, current - 1), current * 2, current * 1000, current + int(rng.integers(2, 4096))]
    return int(vals[int(rng.integers(0, len(vals)))]) & top


def _mcap_fields(buf: bytes) -> list[tuple[int, int]]:
    """(offset, width) of every top-level MCAP record length (opcode u8, length u64)."""
    out, pos = [], 8
    while pos + 9 <= len(buf) and len(out) < 10_000:
        (n,) = struct.unpack_from("<Q", buf, pos + 1)
        out.append((pos + 1, 8))
        pos += 9 + n
    return out


def _ros1_fields(buf: bytes) -> list[tuple[int, int]]:
    """(offset, 4) of ROS 1 record header / data lengths and header field lengths (top level)."""
    out, pos = [], 13  # after "#ROSBAG V2.0\n"
    while pos + 4 <= len(buf) and len(out) < 10_000:
        (hl,) = struct.unpack_from("<I", buf, pos)
        out.append((pos, 4))
        f = pos + 4
        while f + 4 <= min(pos + 4 + hl, len(buf)):
            (fl,) = struct.unpack_from("<I", buf, f)
            out.append((f, 4))
            f += 4 + fl
        d = pos + 4 + hl
        if d + 4 > len(buf):
            break
        (dl,) = struct.unpack_from("<I", buf, d)
        out.append((d, 4))
        pos = d + 4 + dl
    return out


def _aedat4_fields(buf: bytes) -> list[tuple[int, int]]:
    """(offset, 4) of the AEDAT4 header size and every packet's stream id and size."""
    if len(buf) < 18:
        return []
    (hs,) = struct.unpack_from("<i", buf, 14)
    out, pos = [(14, 4)], 18 + max(0, hs)
    while pos + 8 <= len(buf) and len(out) < 10_000:
        (n,) = struct.unpack_from("<i", buf, pos + 4)
        out += [(pos, 4), (pos + 4, 4)]
        pos += 8 + max(0, n)
    return out


def _length(buf: bytearray, fmt: str, rng) -> str:
    walk = {"mcap-array": _mcap_fields, "mcap-packet": _mcap_fields, "ros1": _ros1_fields,
            "aedat4": _aedat4_fields}.get(fmt)
    fields = walk(bytes(buf)) if walk else []
    if not fields:
        return _int(buf, rng)
    off, width = fields[int(rng.integers(0, len(fields)))]
    (cur,) = struct.unpack_from(_WIDTHS[width], buf, off)
    val = _extreme(rng, width, cur)
    struct.pack_into(_WIDTHS[width], buf, off, val)
    return f"length: u{8 * width} at {off}: {cur} -> {val}"


def _int(buf: bytearray, rng) -> str:
    width = int(rng.choice([1, 2, 4, 8]))
    if len(buf) < width:
        return "int: file too short, unchanged"
    off = min(_pos(rng, len(buf)), len(buf) - width)
    val = _extreme(rng, width)
    struct.pack_into(_WIDTHS[width], buf, off, val)
    return f"int: u{8 * width} at {off} = {val}"


def _raw_text(data: bytes, rng) -> tuple[bytes, str] | None:
    """A Prophesee RAW header line edited: a value changed, or the line dropped or doubled."""
    end, lines = 0, []
    while data.startswith(b"%", end):
        nl = data.find(b"\n", end)
        if nl < 0:
            break
        lines.append((end, nl + 1))
        end = nl + 1
    if not lines:
        return None
    a, b = lines[int(rng.integers(0, len(lines)))]
    line = data[a:b]
    op = int(rng.integers(0, 4))
    if op == 0:
        return data[:a] + data[b:], f"text: header line {line.strip()!r} dropped"
    if op == 1:
        return data[:b] + line + data[b:], f"text: header line {line.strip()!r} doubled"
    new = _edit_text(line, rng)
    return data[:a] + new + data[b:], f"text: header line {line.strip()!r} -> {new.strip()!r}"


def _edit_text(run: bytes, rng) -> bytes:
    """A number of ``run`` replaced by an extreme value, else one character changed."""
    nums = list(re.finditer(rb"-?\d+(\.\d+)?", run))
    if nums and rng.random() < 0.8:
        m = nums[int(rng.integers(0, len(nums)))]
        val = _TEXT_VALUES[int(rng.integers(0, len(_TEXT_VALUES)))]
        return run[:m.start()] + val + run[m.end():]
    i = int(rng.integers(0, max(1, len(run))))
    return run[:i] + bytes([int(rng.integers(32, 127))]) + run[i + 1:]


def _text(data: bytes, fmt: str, rng) -> tuple[bytes, str]:
    if fmt.startswith("raw-"):
        got = _raw_text(data, rng)
        if got is not None:
            return got
    runs = list(re.finditer(rb"[ -~]{6,}", data[:1 << 16]))
    if not runs:
        buf = bytearray(data)
        return bytes(buf), _int(buf, rng)
    m = runs[int(rng.integers(0, len(runs)))]
    new = _edit_text(m.group(), rng)
    return data[:m.start()] + new + data[m.end():], f"text: {m.group()[:40]!r} at {m.start()} -> {new[:40]!r}"


def mutate(data: bytes, fmt: str, case_seed: int, kind: str | None = None) -> tuple[bytes, str]:
    """``data`` mutated by case ``case_seed`` of format ``fmt``: (new bytes, what was done)."""
    rng = np.random.default_rng([int(case_seed), zlib.crc32(fmt.encode())])
    kind = kind or KINDS[int(rng.integers(0, len(KINDS)))]
    n = len(data)
    if kind == "truncate":
        cut = _pos(rng, n)
        return data[:cut], f"truncate: {cut} of {n} bytes kept"
    if kind == "append":
        k = int(rng.integers(1, 8193))
        return data + rng.integers(0, 256, k, dtype=np.uint8).tobytes(), f"append: {k} random bytes"
    if kind == "text":
        return _text(data, fmt, rng)
    buf = bytearray(data)
    if kind == "byte":
        pos = sorted({_pos(rng, n) for _ in range(int(rng.integers(1, 17)))})
        for p in pos:
            buf[p] = int(rng.integers(0, 256))
        what = f"byte: {len(pos)} bytes at {pos[:4]}{'...' if len(pos) > 4 else ''}"
    elif kind == "bit":
        pos = sorted({_pos(rng, n) for _ in range(int(rng.integers(1, 17)))})
        for p in pos:
            buf[p] ^= 1 << int(rng.integers(0, 8))
        what = f"bit: {len(pos)} bits at {pos[:4]}{'...' if len(pos) > 4 else ''}"
    elif kind == "zero":
        p, k = _pos(rng, n), int(rng.integers(1, 4097))
        buf[p:p + k] = bytes(len(buf[p:p + k]))
        what = f"zero: {min(k, n - p)} bytes at {p}"
    elif kind == "int":
        what = _int(buf, rng)
    elif kind == "length":
        what = _length(buf, fmt, rng)
    else:
        raise ValueError(f"unknown mutation {kind!r}; known: {', '.join(KINDS)}")
    return bytes(buf), what
