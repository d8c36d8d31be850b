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


def test_mask_box_png_is_the_dense_masks_png_byte_for_byte():
    from evperiscope.viz.imaging import MaskBox, mask_source

    rng = np.random.default_rng(11)
    for trial in range(300):
        W, H = int(rng.integers(1, 700)), int(rng.integers(1, 500))
        h, w = int(rng.integers(0, H + 1)), int(rng.integers(0, W + 1))
        x0, y0 = int(rng.integers(0, W - w + 1)), int(rng.integers(0, H - h + 1))  # any bit offset
        roi = np.where(rng.random((h, w)) < rng.random(), 255, 0).astype(np.uint8)
        box = MaskBox(roi if trial % 5 else None, x0, y0, W, H)
        assert box.png() == encode_mask(box.dense()) == encode_mask(box), (W, H, x0, y0, h, w)
    # mask_source copies the box while the dense mask is not built, else gives the dense mask
    seg = SimpleNamespace(roi=np.full((2, 3), 255, np.uint8), x0=5, y0=1, width=16, height=4)
    res = SimpleNamespace(_mask=None, _segmentation=seg, mask="dense")
    box = mask_source(res)
    assert isinstance(box, MaskBox) and box.roi is not seg.roi
    seg.roi[:] = 0  # the pipeline reusing its buffer does not change the taken box
    assert int(box.dense().sum()) == 6 * 255 and box.dense()[1, 5] == 255
    assert mask_source(SimpleNamespace(_mask=np.zeros((4, 16), np.uint8), _segmentation=seg, mask="dense")) == "dense"


def test_yaw_arrow_projection_matches_the_camera_model():
    from evperiscope.camera import default_camera
    from evperiscope.viz.rerun_bridge.shapes import _project_rectified2

    cam = default_camera()
    pts = np.random.default_rng(2).normal(size=(50, 3)) * [0.5, 0.5, 0.3] + [0, 0, 1.5]
    pts[:, 2] = np.abs(pts[:, 2]) + 0.01
    np.testing.assert_array_equal(_project_rectified2(cam, pts), cam.project_rectified(pts))


def test_scaled_capture_gives_the_same_image_and_jpeg_as_a_copied_one():
    from evperiscope.perception.fastdecay import FastDecay
    from evperiscope.viz.imaging import decay_source

    st = FastDecay(40, 30)
    rng = np.random.default_rng(8)
    st.acc[rng.choice(st.acc.size, 200, replace=False)] = rng.random(200).astype(np.float32) * 3.0
    st.t_end_us, st.t_ref_us, st.tau_us, st.k = 1000, 0, 5000.0, 7
    full, scaled = st.capture(), st.capture(scaled=True)
    np.testing.assert_array_equal(scaled.u8(), full.u8())
    assert int(scaled.u8().max()) == 255
    with pytest.raises(RuntimeError):
        scaled.idx  # noqa: B018 - the float pixels are not kept
    for colormap in (False, True):
        assert DecayJpeg(colormap=colormap).encode(scaled) == DecayJpeg(colormap=colormap).encode(full)
    before = scaled.u8().copy()
    DecayJpeg(colormap=False).encode(scaled)
    np.testing.assert_array_equal(scaled.u8(), before)  # the grey table is not applied in place
    # decay_source(scaled=True) asks a live state for it; a state without the option gives its copy
    res = SimpleNamespace(_decay=None, _snapshot=SimpleNamespace(state=st, k=7))
    assert decay_source(res, scaled=True)._u8img is not None and decay_source(res)._u8img is None
    st.acc[:] = 0.0
    assert int(st.capture(scaled=True).u8().max()) == 0
