"""Image encoders of the Rerun bridge: the 1-bit mask PNG and the buffer-reusing decay JPEG."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from evperiscope.viz.imaging import DecayJpeg, _LUT, decay_u8_from, encode_decay_u8, encode_mask


@pytest.mark.parametrize("shape", [(480, 640), (260, 346), (7, 13), (1, 1)])
def test_mask_png_is_lossless_one_bit(shape):
    rng = np.random.default_rng(shape[0])
    mask = np.where(rng.random(shape) < 0.05, 255, 0).astype(np.uint8)
    mask[: shape[0] // 2, : shape[1] // 3] = 255  # a block: long runs as well as isolated pixels
    png = encode_mask(mask)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[24] == 1 and png[25] == 0  # bit depth 1, greyscale
    back = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.shape == shape
    np.testing.assert_array_equal(back > 0, mask > 0)
    # bool and 0/1 masks give the same file
    assert encode_mask(mask > 0) == png == encode_mask((mask > 0).astype(np.uint8))


def test_mask_png_is_small_for_sparse_masks():
    mask = np.zeros((480, 640), np.uint8)
    for u, v in ((100, 80), (300, 90), (310, 300), (120, 310)):
        cv2.circle(mask, (u, v), 12, 255, -1)
    assert len(encode_mask(mask)) < 1500


def _snapshots(rng, n_frames: int, width: int = 64, height: int = 48):
    out = []
    for k in range(n_frames):
        n = int(rng.integers(0, width * height // 3)) if k != 3 else 0  # frame 3: nothing live
        idx = np.sort(rng.choice(width * height, n, replace=False)).astype(np.int32)
        val = rng.random(n).astype(np.float32) * (0.0 if k == 5 else 3.0)  # frame 5: all zero values
        out.append(SimpleNamespace(idx=idx, val=val, width=width, height=height))
    return out


def test_decay_jpeg_reuses_buffers_and_matches_the_plain_encoder():
    rng = np.random.default_rng(7)
    enc = DecayJpeg(jpeg_quality=80)
    for src in _snapshots(rng, 12):
        u8 = decay_u8_from(src)
        np.testing.assert_array_equal(enc.image(src), cv2.applyColorMap(u8, _LUT))  # no stale pixels
        assert enc.encode(src) == encode_decay_u8(u8, 80)
    dense = rng.random((48, 64)).astype(np.float32)
    np.testing.assert_array_equal(enc.image(dense), cv2.applyColorMap(decay_u8_from(dense), _LUT))
    big = _snapshots(rng, 1, 128, 96)[0]  # a new size: new buffers
    assert enc.image(big).shape == (96, 128, 3)
    assert enc.encode(None) is None


def test_grey_decay_jpeg_is_the_brightness_of_the_inferno_image():
    from evperiscope.viz.imaging import _GREY_LUT

    rng = np.random.default_rng(8)
    grey = DecayJpeg(jpeg_quality=90, colormap=False)
    for src in _snapshots(rng, 6):
        u8 = decay_u8_from(src)
        img = grey.image(src)
        assert img.ndim == 2  # one channel
        colour = cv2.applyColorMap(u8, _LUT)
        np.testing.assert_array_equal(img, cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY))  # its luma, pixel by pixel
        back = cv2.imdecode(np.frombuffer(grey.encode(src), np.uint8), cv2.IMREAD_UNCHANGED)
        assert back.ndim == 2 and np.abs(back.astype(int) - img).mean() < 3.0
    # brighter decay, brighter grey; black stays black
    assert _GREY_LUT[0] == 0 and np.all(np.diff(_GREY_LUT.astype(int)) >= 0) and _GREY_LUT[255] > 230


def test_decay_source_prefers_a_cheap_capture_and_scans_later():
    from evperiscope.viz.imaging import decay_source

    scans = []

    class Captured:  # pixels scanned only when read (on the image worker)
        width, height = 8, 4

        @property
        def idx(self):
            scans.append("idx")
            return np.array([1, 9], np.int32)

        @property
        def val(self):
            return np.array([1.0, 0.5], np.float32)

    class State:
        k = 3

        def snapshot(self):
            raise AssertionError("the dense scan runs on the run loop's thread")

        def capture(self):
            return Captured()

    result = SimpleNamespace(_decay=None, _snapshot=SimpleNamespace(state=State(), k=3))
    src = decay_source(result)
    assert scans == []  # nothing scanned yet
    u8 = decay_u8_from(src)
    assert scans and u8.shape == (4, 8) and u8.reshape(-1)[1] == 255 and u8.reshape(-1)[9] == 128
    stale = SimpleNamespace(_decay=None, _snapshot=SimpleNamespace(state=State(), k=2))  # the pipeline moved on
    assert decay_source(stale) is None
