"""Image helpers shared by the Rerun bridge and the tuning panel (no viewer imports).

The decay image is shown square-root scaled through the inferno colormap (the
scaling is folded into a 256-entry lookup table, about 0.3 ms for 640 x 480);
the mask is sent as a 1-bit PNG (bits packed by numpy, run-length deflate:
about 0.1 ms and well under 1 kB for 640 x 480). :class:`DecayJpeg` keeps its
uint8 and BGR buffers from frame to frame.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np


def _sqrt_inferno_lut() -> np.ndarray:
    ramp = np.sqrt(np.arange(256) / 255.0) * 255.0
    return cv2.applyColorMap(np.round(ramp).astype(np.uint8).reshape(256, 1), cv2.COLORMAP_INFERNO)


_LUT = _sqrt_inferno_lut()  # 256 x 1 x 3 BGR: square-root scaling folded into the colormap
# grey: the brightness (BT.601 luma) of the inferno image, so faint pixels stay as visible as in colour
_GREY_LUT = np.ascontiguousarray(cv2.cvtColor(_LUT, cv2.COLOR_BGR2GRAY).reshape(256))


def colormap_decay(decay: np.ndarray, scale: float | None = None) -> np.ndarray:
    """A BGR uint8 image of a decay image (square-root scaled inferno, 0 .. max or 0 .. scale)."""
    d = np.asarray(decay, dtype=np.float32)
    m = float(scale) if scale else float(d.max()) if d.size else 0.0
    if m <= 0 or not np.isfinite(m):
        u8 = np.zeros(d.shape, np.uint8)
    else:
        u8 = cv2.convertScaleAbs(d, alpha=255.0 / m)
    return cv2.applyColorMap(u8, _LUT)


def encode_decay(decay: np.ndarray, jpeg_quality: int = 75, scale: float | None = None) -> bytes:
    ok, buf = cv2.imencode(".jpg", colormap_decay(decay, scale), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    return buf.tobytes()


def decay_source(result, scaled: bool = False):
    """What :func:`decay_u8_from` needs of a window result, taken *now* (before the pipeline's next step).

    ``scaled=True`` (the Rerun bridge): a state that can give its uint8 image at once does so
    (``capture(scaled=True)``: cheaper on this thread than copying the state; only ``u8()`` works then).

    The sparse non-zero pixels when the pipeline has them (a snapshot with
    ``idx``, ``val``, ``width``, ``height``, or a lazy one whose live state can
    still give them: no dense image is built), else the dense ``result.decay``,
    else None.
    """
    snap = getattr(result, "_snapshot", None)
    if getattr(result, "_decay", None) is None and snap is not None and not hasattr(snap, "idx"):
        state = getattr(snap, "state", None)
        if state is not None and getattr(state, "k", None) == getattr(snap, "k", object()) \
                and callable(getattr(state, "snapshot", None)):
            try:
                # a state may offer a cheaper ``capture()``: a copy now, the pixel scan later (on the
                # viewer's thread) when its ``idx`` / ``val`` are read; ``width`` / ``height`` as a snapshot
                capture = getattr(state, "capture", None)
                if callable(capture):
                    if scaled:
                        try:
                            return capture(scaled=True)
                        except TypeError:  # a state without the scaled form
                            pass
                    return capture()
                snap = state.snapshot()
            except Exception:  # noqa: BLE001 - any surprise: use the public dense image below
                snap = None
    if snap is not None and all(hasattr(snap, a) for a in ("idx", "val", "width", "height")):
        return snap
    return getattr(result, "decay", None)


def decay_u8_from(src) -> np.ndarray | None:
    """uint8 decay image (0 .. its maximum) from :func:`decay_source`'s output (any thread)."""
    if src is None:
        return None
    if callable(getattr(src, "u8", None)):
        return src.u8()
    if hasattr(src, "idx"):
        val = np.asarray(src.val, dtype=np.float32)
        u8 = np.zeros(int(src.width) * int(src.height), np.uint8)
        m = float(val.max()) if val.size else 0.0
        if m > 0 and np.isfinite(m):
            u8[np.asarray(src.idx)] = cv2.convertScaleAbs(val, alpha=255.0 / m).ravel()
        return u8.reshape(int(src.height), int(src.width))
    d = np.asarray(src, dtype=np.float32)
    m = float(d.max()) if d.size else 0.0
    if m <= 0 or not np.isfinite(m):
        return np.zeros(d.shape, np.uint8)
    return cv2.convertScaleAbs(d, alpha=255.0 / m)


def decay_u8(result) -> np.ndarray | None:
    """The decay image of a window result scaled to uint8 (0 .. its maximum), or None.

    Sparse pixels when available (cheaper than building the dense float
    image), the dense ``result.decay`` otherwise; both give the same pixels.
    Call it before the pipeline's next step.
    """
    return decay_u8_from(decay_source(result))


def encode_decay_u8(u8: np.ndarray, jpeg_quality: int = 75) -> bytes:
    """JPEG of a uint8-scaled decay image through the square-root inferno colormap."""
    ok, buf = cv2.imencode(".jpg", cv2.applyColorMap(u8, _LUT), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    return buf.tobytes()


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = _png_chunk(b"IEND", b"")


def encode_mask(mask) -> bytes:
    """A 1-bit greyscale PNG of ``mask > 0`` (lossless; a 640 x 480 mask takes under 1 kB).

    The rows are bit-packed by numpy and deflated with zlib's run-length
    strategy (a mask is mostly long runs of zeros), which beats OpenCV's
    bilevel PNG writer on the same pixels. ``mask`` may also be a
    :class:`MaskBox` (:func:`mask_source`): the same PNG, only the box is packed.
    """
    if isinstance(mask, MaskBox):
        return mask.png()
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"a mask is a 2D array, got shape {m.shape}")
    h, w = m.shape
    bits = np.packbits(m > 0, axis=1)  # 1 = white, MSB first (the PNG bit order)
    rows = np.zeros((h, bits.shape[1] + 1), np.uint8)  # a filter byte (0: none) before each row
    rows[:, 1:] = bits
    return _png_1bit(rows, w, h)


def _png_1bit(rows: np.ndarray, w: int, h: int) -> bytes:
    z = zlib.compressobj(1, zlib.DEFLATED, 15, 9, zlib.Z_RLE)
    data = z.compress(rows) + z.flush()
    return (_PNG_MAGIC + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0))
            + _png_chunk(b"IDAT", data) + _PNG_END)


class MaskBox:
    """A window's mask as its foreground box: ``roi`` (h, w) at (``x0``, ``y0``) in a ``width`` x
    ``height`` image, zero elsewhere. :meth:`png` is :func:`encode_mask` of the dense mask, byte for
    byte, without building or scanning the dense image."""

    __slots__ = ("roi", "x0", "y0", "width", "height")

    def __init__(self, roi: np.ndarray | None, x0: int, y0: int, width: int, height: int) -> None:
        self.roi, self.x0, self.y0, self.width, self.height = roi, int(x0), int(y0), int(width), int(height)

    def dense(self) -> np.ndarray:
        m = np.zeros((self.height, self.width), np.uint8)
        if self.roi is not None and self.roi.size:
            h, w = self.roi.shape
            m[self.y0:self.y0 + h, self.x0:self.x0 + w] = self.roi
        return m

    def png(self) -> bytes:
        W, H = self.width, self.height
        rows = np.zeros((H, (W + 7) // 8 + 1), np.uint8)  # filter byte 0, then the packed row
        roi = self.roi
        if roi is not None and roi.size:
            h, w = roi.shape
            b0, b1 = self.x0 // 8, (self.x0 + w + 7) // 8
            tmp = np.zeros((h, 8 * (b1 - b0)), bool)
            off = self.x0 - 8 * b0
            np.greater(roi, 0, out=tmp[:, off:off + w])
            rows[self.y0:self.y0 + h, 1 + b0:1 + b1] = np.packbits(tmp, axis=1)
        return _png_1bit(rows, W, H)


def mask_source(result):
    """What :func:`encode_mask` needs of a window result's mask, taken now: a :class:`MaskBox` with a copy
    of the pipeline's foreground box when the dense mask was not built yet (no 300 kB image on the run
    loop's thread), else the dense ``result.mask`` (None without one)."""
    seg = getattr(result, "_segmentation", None)
    if getattr(result, "_mask", None) is None and seg is not None and all(
            hasattr(seg, a) for a in ("roi", "x0", "y0", "width", "height")):
        roi = seg.roi
        if roi is None or (isinstance(roi, np.ndarray) and roi.ndim == 2):
            return MaskBox(None if roi is None else roi.copy(), seg.x0, seg.y0, seg.width, seg.height)
    return getattr(result, "mask", None)


class DecayJpeg:
    """JPEGs of decay images (square-root inferno), reusing the uint8 and BGR buffers between frames.

    Same bytes as ``encode_decay_u8(decay_u8_from(src))``. The whole image goes
    through OpenCV's table lookup: numpy's fancy indexing of 3-byte pixels costs
    more once a snapshot has a few thousand live pixels. Not thread-safe: one
    per thread.
    """

    def __init__(self, jpeg_quality: int = 75, colormap: bool = True) -> None:
        self.params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        self.colormap = bool(colormap)  # False: grey, the inferno image's luma (one channel, ~40 % cheaper)
        self._u8: np.ndarray | None = None
        self._bgr: np.ndarray | None = None

    def image(self, src) -> np.ndarray | None:
        """The BGR image (grey when ``colormap`` is False) of :func:`decay_source`'s output (a view of the
        reused buffer), or None."""
        if src is None:
            return None
        if callable(getattr(src, "u8", None)):  # a captured state: scaled straight from its dense copy
            h, w = int(src.height), int(src.width)
            if self._u8 is None or self._u8.shape != (h, w):
                self._u8 = np.empty((h, w), np.uint8)
            u8 = src.u8(self._u8)
        elif hasattr(src, "idx"):
            h, w = int(src.height), int(src.width)
            if self._u8 is None or self._u8.shape != (h, w):
                self._u8 = np.empty((h, w), np.uint8)
            u8 = self._u8
            u8.fill(0)
            val = np.asarray(src.val, dtype=np.float32)
            m = float(val.max()) if val.size else 0.0
            if m > 0 and np.isfinite(m):
                u8.reshape(-1)[np.asarray(src.idx)] = cv2.convertScaleAbs(val, alpha=255.0 / m).ravel()
        else:
            u8 = decay_u8_from(src)
        if not self.colormap:
            if u8 is not self._u8 and self._u8 is not None and self._u8.shape == u8.shape:
                return cv2.LUT(u8, _GREY_LUT, dst=self._u8)  # a scaled capture's own image stays as it is
            return cv2.LUT(u8, _GREY_LUT, dst=u8 if u8 is self._u8 else None)
        if self._bgr is None or self._bgr.shape[:2] != u8.shape:
            self._bgr = np.empty(u8.shape + (3,), np.uint8)
        return cv2.applyColorMap(u8, _LUT, dst=self._bgr)

    def encode(self, src) -> bytes | None:
        img = self.image(src)
        if img is None:
            return None
        ok, buf = cv2.imencode(".jpg", img, self.params)
        return buf.tobytes()


def decay_rgb(decay: np.ndarray, max_width: int | None = None) -> np.ndarray:
    """RGB uint8 colormapped decay image (float image, or uint8 from :func:`decay_u8`),
    optionally downscaled to ``max_width`` columns."""
    d = np.asarray(decay)
    bgr = cv2.applyColorMap(d, _LUT) if d.dtype == np.uint8 else colormap_decay(d)
    if max_width and bgr.shape[1] > max_width:
        f = max_width / bgr.shape[1]
        bgr = cv2.resize(bgr, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def mask_rgb(mask: np.ndarray, max_width: int | None = None) -> np.ndarray:
    m = np.asarray(mask)
    m = np.where(m > 0, 255, 0).astype(np.uint8)
    if max_width and m.shape[1] > max_width:
        f = max_width / m.shape[1]
        m = cv2.resize(m, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(np.repeat(m[:, :, None], 3, axis=2))
