"""Clean the thresholded decay image: opening, dilation, foreground pixels.

The threshold is ``mean + k * std`` of the non-zero pixels of S (those above
``nonzero_floor``), capped at ``PEAK_FRACTION`` of the brightest pixel; it is
taken inside the decay kernel (:class:`~evperiscope.perception.fastdecay.FastDecay`),
which hands over the thresholded bounding box. Morphology runs with OpenCV on
that box only (plus a margin as wide as the kernels), which gives the same
mask as on the full image.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import cv2
import numpy as np

_KERNELS: dict[int, np.ndarray] = {}


def _kernel(k: int) -> np.ndarray:
    if k not in _KERNELS:
        _KERNELS[k] = np.ones((k, k), dtype=np.uint8)
    return _KERNELS[k]


@dataclass(frozen=True)
class Segmentation:
    """The cleaned foreground of one window."""

    width: int
    height: int
    threshold: float
    n_above: int  # pixels above the threshold before morphology
    points: np.ndarray = field(repr=False)  # (N, 2) int32 (u, v) foreground pixels after morphology
    roi: np.ndarray | None = field(default=None, repr=False)  # uint8 mask of the bounding box
    x0: int = 0
    y0: int = 0

    def mask(self) -> np.ndarray:
        """Dense uint8 (H, W) mask, 0 / 255."""
        m = np.zeros((self.height, self.width), dtype=np.uint8)
        if self.roi is not None:
            h, w = self.roi.shape
            m[self.y0:self.y0 + h, self.x0:self.x0 + w] = self.roi
        return m


PEAK_FRACTION = 0.35
"""The threshold never exceeds this fraction of the brightest pixel.

The cap matters at close range only: when the propeller discs make up most of the non-zero pixels,
mean + std falls inside the discs' own brightness range and the dimmer discs (slower rotor, less
contrast) would be cut away. Elsewhere mean + std is far below it."""


def roi_margin(open_kernel_px: int, dilate_kernel_px: int) -> int:
    """Border kept around the foreground box so that morphology on the box equals the full image."""
    ko = int(open_kernel_px) if open_kernel_px and open_kernel_px > 1 else 0
    kd = int(dilate_kernel_px) if dilate_kernel_px and dilate_kernel_px > 1 else 0
    return ko + kd + 1


def clean_roi(roi: np.ndarray, x0: int, y0: int, thr: float, n_above: int, width: int, height: int,
              open_kernel_px: int, dilate_kernel_px: int) -> Segmentation:
    """Opening then dilation of a thresholded box, and its foreground pixels (full-image coordinates)."""
    empty = np.zeros((0, 2), dtype=np.int32)
    if n_above == 0 or roi.size == 0:
        return Segmentation(width, height, thr, 0, empty)
    ko = int(open_kernel_px) if open_kernel_px and open_kernel_px > 1 else 0
    kd = int(dilate_kernel_px) if dilate_kernel_px and dilate_kernel_px > 1 else 0
    if ko and kd and ko % 2 and kd % 2:
        # opening then dilation = erosion by ko, then one dilation by ko + kd - 1 (two centred odd squares
        # dilate like one square of the summed reach): one OpenCV pass less
        roi = cv2.dilate(cv2.erode(roi, _kernel(ko)), _kernel(ko + kd - 1))
    else:
        if ko:
            roi = cv2.morphologyEx(roi, cv2.MORPH_OPEN, _kernel(ko))
        if kd:
            roi = cv2.dilate(roi, _kernel(kd))
    pts = cv2.findNonZero(roi)
    if pts is None:
        return Segmentation(width, height, thr, n_above, empty, roi, x0, y0)
    pts = pts.reshape(-1, 2)
    if x0 or y0:
        pts = _offset(pts, x0, y0)
    return Segmentation(width, height, thr, n_above, pts, roi, x0, y0)


_LITTLE = sys.byteorder == "little"


def _offset(pts: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """``pts + (x0, y0)`` for (N, 2) int32 points, as one int64 add per point (numpy's add over rows of
    two costs far more per row). Exact: u + x0 < 2^31, so no carry into v."""
    if _LITTLE and pts.flags.c_contiguous and 0 <= x0 and 0 <= y0:
        return (pts.view(np.int64) + np.int64(int(x0) + (int(y0) << 32))).view(np.int32)
    return pts + np.array([x0, y0], dtype=np.int32)


__all__ = ["Segmentation", "clean_roi", "roi_margin", "PEAK_FRACTION"]
