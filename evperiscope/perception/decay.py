"""The leaky decay image S of the paper: its snapshot type and the undistortion lookup.

S(u, v) <- S(u, v) exp(-(t_end - t_last)/tau) + sum_i exp(-(t_end - t_i)/tau) [u_i, v_i]

is stored as a *time-scaled accumulator* ``A`` with ``S = A * exp(-(t_end - t_ref)/tau)``:
an event at ``t_i`` adds ``exp((t_i - t_ref)/tau)`` to its pixel and nothing is
multiplied when time moves on. ``t_ref`` is moved forward (the accumulator
renormalized) only every ``RENORM_TAUS`` time constants. The pipeline's implementation
is :class:`~evperiscope.perception.fastdecay.FastDecay`. Events are moved to
rectified pixels through the camera's undistortion table (:func:`undistort_lookup`,
:func:`fused_lookup`). Polarity is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RENORM_TAUS = 10.0
"""Renormalize the accumulator when ``t_end - t_ref`` exceeds this many tau (weights up to e^10 ~ 2e4 in
float32: a pixel's sum keeps 7 significant digits; float32 halves the memory the scatter walks)."""


def fused_lookup(table) -> tuple[np.ndarray, np.ndarray]:
    """Flat (rectified index or -1, weight) per raw pixel from :func:`undistort_lookup`'s tables."""
    u, v, w = table
    W = u.shape[1]
    ridx = np.where(u >= 0, v.astype(np.int64) * W + u.astype(np.int64), -1).astype(np.int32).ravel()
    return ridx, np.ascontiguousarray(w, dtype=np.float32).ravel()


@dataclass(frozen=True)
class DecaySnapshot:
    """The decay image at the end of one window, as its non-zero pixels (flat indices, values)."""

    width: int
    height: int
    idx: np.ndarray = field(repr=False)  # int32 flat indices v * width + u
    val: np.ndarray = field(repr=False)  # float32 values of S

    def image(self) -> np.ndarray:
        """The dense float32 (H, W) decay image in rectified pixels."""
        img = np.zeros(self.width * self.height, dtype=np.float32)
        img[self.idx] = self.val
        return img.reshape(self.height, self.width)


def undistort_lookup(camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u_rect, v_rect, weight)`` per raw pixel.

    Rounding through the table sends one raw pixel to some rectified pixels and
    two or four to their neighbours (a moire pattern that the threshold and the
    opening tear apart), and the lens changes how much rectified area a raw
    pixel covers (a gradient that biases centroids outward). The weight of a raw
    pixel is 1 / (rectified area of all raw pixels rounding to the same rectified
    pixel), so that S is the event density per rectified pixel area: what an
    ideal pinhole sensor would see.
    """
    u, v = camera.undistort_table
    H, W = u.shape
    ok = u >= 0
    vv, uu = np.mgrid[0:H, 0:W]
    rect = camera.undistort_pixels(np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64))
    ru = rect[:, 0].reshape(H, W)
    rv = rect[:, 1].reshape(H, W)
    dudx, dudy = np.gradient(ru, axis=1), np.gradient(ru, axis=0)
    dvdx, dvdy = np.gradient(rv, axis=1), np.gradient(rv, axis=0)
    area = np.abs(dudx * dvdy - dudy * dvdx)
    area = np.where(np.isfinite(area), area, 0.0)
    flat = v.astype(np.int64) * W + u.astype(np.int64)
    tot = np.bincount(flat[ok], weights=area[ok], minlength=W * H)
    w = np.zeros(u.shape, dtype=np.float64)
    good = ok & (tot[np.where(ok, flat, 0)] > 1e-9)
    w[good] = 1.0 / tot[flat[good]]
    return u, v, w


__all__ = ["DecaySnapshot", "undistort_lookup", "fused_lookup", "RENORM_TAUS"]
