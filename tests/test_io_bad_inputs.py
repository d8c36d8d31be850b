"""Bad input costs one error line (or a warning keeping what was read), never a traceback or a huge allocation.

Crafted sizes, calibrations, configs and flags through ``evperiscope run`` / ``info``. The cases
that would allocate gigabytes when unchecked run in a subprocess under an address-space cap, so an
unchecked size fails the test with a MemoryError instead of exhausting the machine.
"""

from __future__ import annotations

import os
import re
import resource
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evperiscope.cli.main import main
from evperiscope.io.hdf5 import write_hdf5
from evperiscope.io.prophesee import write_raw

from _util import random_events

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_MCAP = ROOT / "recordings" / "hover-2m_0.2s.mcap"
MEMORY_CAP = 3 << 30  # bytes of address space for the subprocess cases


def _capped(*argv) -> tuple[int, str]:
    """(exit code, stderr) of ``python -m evperiscope ARGV`` with its address space capped."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "evperiscope", *map(str, argv)], capture_output=True, text=True,
                       timeout=180, env=env, preexec_fn=limit)
    return r.returncode, r.stderr


def _main(capsys, *argv) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def _one_error(rc: int, err: str, needle: str) -> None:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1, err
    assert re.search(r"^evperiscope \w+: error: ", lines[0]) and needle in lines[0], err


@pytest.fixture(scope="module")
def small_raw(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("raw") / "ok.raw"
    write_raw(p, random_events(2000, 1, span_us=20_000), 640, 480)
    return p


# ------------------------------------------------------------------ sizes from headers and flags

def test_raw_header_sensor_size_is_refused_before_allocating(tmp_path, small_raw):
    bad = tmp_path / "huge.raw"
    bad.write_bytes(small_raw.read_bytes().replace(b"% geometry 640x480", b"% geometry 65535x65535"))
    rc, err = _capped("run", bad, "--no-progress")
    _one_error(rc, err, "sensor width 65535")


def test_rotors_flag_out_of_range_is_refused(small_raw):
    rc, err = _capped("run", small_raw, "--no-progress", "--rotors", 1000000)
    _one_error(rc, err, "--rotors")


@pytest.mark.parametrize("flag", ["--start=nan", "--end=inf", "--start=-1", "--end=-inf"])
def test_non_finite_or_negative_times_are_refused(capsys, small_raw, flag):
    rc, err = _main(capsys, "run", small_raw, "--no-progress", flag)
    _one_error(rc, err, flag.split("=")[0])


# ------------------------------------------------------------------ MCAP and zstd

def _first_chunk(data: bytes) -> int:
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            return pos
        pos += 9 + length
    raise AssertionError("no chunk in the sample")


@pytest.mark.parametrize("field", ["data_length", "uncompressed_size"])
def test_corrupted_mcap_chunk_warns_and_keeps_what_was_read(tmp_path, field):
    data = bytearray(SAMPLE_MCAP.read_bytes())
    pos = _first_chunk(bytes(data))
    comp_len = struct.unpack_from("<I", data, pos + 9 + 28)[0]
    if field == "data_length":  # a record length far past the file (was a MemoryError)
        struct.pack_into("<Q", data, pos + 9 + 32 + comp_len, 1 << 60)
    else:  # a zstd chunk claiming 2^64 - 1 bytes (was an OverflowError)
        struct.pack_into("<Q", data, pos + 9 + 16, (1 << 64) - 1)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rc, err = _capped("run", bad, "--no-progress")
    assert "Traceback" not in err and rc == 0, err
    warn = {ln for ln in err.splitlines() if ln.startswith("warning:")}
    assert len(warn) == 1 and all("truncated MCAP" in w and "bytes unreadable" in w for w in warn), err


# ------------------------------------------------------------------ HDF5

def test_damaged_hdf5_btree_gives_one_error_line(capsys, tmp_path):
    good = tmp_path / "ok.h5"
    write_hdf5(good, random_events(5000, 2), 640, 480)
    data = good.read_bytes()
    trees = [m.start() for m in re.finditer(b"TREE", data)]
    assert len(trees) >= 3  # the group's and the event datasets' chunk B-trees
    for k, off in enumerate(trees):
        b = bytearray(data)
        b[off + 24: off + 32] = bytes(x ^ 0xFF for x in b[off + 24: off + 32])
        bad = tmp_path / f"bad{k}.h5"
        bad.write_bytes(bytes(b))
        rc, err = _main(capsys, "info", bad)
        _one_error(rc, err, bad.name)


@pytest.mark.parametrize("attr,value,needle", [("width", 65535, "sensor width 65535"),
                                               ("height", "tall", "attribute height")])
def test_hdf5_size_attributes_are_checked(capsys, tmp_path, attr, value, needle):
    import h5py

    p = tmp_path / "a.h5"
    write_hdf5(p, random_events(100, 3), 640, 480)
    with h5py.File(p, "r+") as f:
        f["events"].attrs[attr] = value
    rc, err = _main(capsys, "info", p)
    _one_error(rc, err, needle)


# ------------------------------------------------------------------ calibration files

XML = """<?xml version="1.0"?>
<opencv_storage>
<cam>
  <camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt>
    <data>{k}</data></camera_matrix>
  <distortion_coefficients type_id="opencv-matrix"><rows>4</rows><cols>1</cols><dt>d</dt>
    <data>-0.0822 0. 0. 0.</data></distortion_coefficients>
  <image_width>{w}</image_width>
  <image_height>480</image_height>
</cam>
<use_fisheye_model>{fish}</use_fisheye_model>
</opencv_storage>
"""
K_OK = "356.660 0. 304.838 0. 356.958 211.372 0. 0. 1."
YAML = """image_width: {w}
image_height: 480
camera_name: dvx
camera_matrix:
  rows: 3
  cols: 3
  data: [{k}]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.1, 0, 0, 0, 0]
"""
K_YAML = "356.66, 0, 304.838, 0, 356.958, 211.372, 0, 0, 1"

CALIBRATIONS = [
    ("xml", dict(k="356.660 0. 304.838 0. 356.958 211.372 0. 0."), "camera_matrix"),  # 8 elements
    ("xml", dict(k=K_OK.replace("356.660", "abc")), "camera_matrix"),
    ("xml", dict(fish=".Nan"), "use_fisheye_model"),
    ("xml", dict(fish=2), "use_fisheye_model"),
    ("xml", dict(w=640.5), "image_width"),
    ("xml", dict(w=4294967295), "image_width"),
    ("xml", dict(k=K_OK[:-2] + "0."), "camera_matrix"),  # K[2][2] = 0
    ("yaml", dict(k=K_YAML.rsplit(",", 1)[0]), "camera_matrix"),  # 8 elements
    ("yaml", dict(k=K_YAML.replace("356.66", "'abc'")), "camera_matrix"),
    ("yaml", dict(k=K_YAML.replace("356.66", "true")), "camera_matrix"),
    ("yaml", dict(w="640.5"), "image_width"),
    ("yaml", dict(w="wide"), "image_width"),
    ("yaml", dict(k=K_YAML[:-1] + "0"), "camera_matrix"),  # K[2][2] = 0
]


@pytest.mark.parametrize("kind,fields,needle", CALIBRATIONS)
def test_bad_calibration_gives_one_line_naming_the_field(capsys, tmp_path, small_raw, kind, fields, needle):
    if kind == "xml":
        text = XML.format(**{"k": K_OK, "w": 640, "fish": 1, **fields})
    else:
        text = YAML.format(**{"k": K_YAML, "w": 640, **fields})
    p = tmp_path / f"calib.{kind}"
    p.write_text(text)
    rc, err = _main(capsys, "run", small_raw, "--no-progress", "--calib", p)
    _one_error(rc, err, needle)


# ------------------------------------------------------------------ TOML config values

CONFIGS = [
    ("[perception]\nwindow_ms = true\n", "perception.window_ms"),
    ("[perception]\ntau_ms = '20'\n", "perception.tau_ms"),
    ("[perception]\nundistort = 1\n", "perception.undistort"),
    ("[perception]\ntau_ms = nan\n", "perception.tau_ms"),
    ("[geometry]\nn_rotors = 1e5\n", "geometry.n_rotors"),
    ("[geometry]\nn_rotors = 3.5\n", "geometry.n_rotors"),
]


@pytest.mark.parametrize("toml,needle", CONFIGS)
def test_bad_config_value_gives_one_line_naming_the_field(capsys, tmp_path, small_raw, toml, needle):
    p = tmp_path / "c.toml"
    p.write_text(toml)
    rc, err = _main(capsys, "run", small_raw, "--no-progress", "--config", p)
    _one_error(rc, err, needle)


@pytest.mark.parametrize("compression", ["LZ4", "ZSTD", "NONE"])
def test_bounded_mcap_reading_gives_what_mcap_gives(tmp_path, compression):
    """Valid files read the same through the bounded chunk reading, streamed and seeked by log time."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from evperiscope.io.ros2.mcap_file import _McapFile

    p = tmp_path / "c.mcap"
    rng = np.random.default_rng(4)
    with open(p, "wb") as f:
        w = Writer(f, compression=getattr(CompressionType, compression), chunk_size=2000)
        w.start()
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        cids = [w.register_channel(t, "cdr", sid) for t in ("/a", "/b")]
        for i in range(300):
            w.add_message(cids[i % 2], log_time=i * 1000, data=rng.bytes(40) + bytes(100), publish_time=i * 1000)
        w.finish()
    with open(p, "rb") as f:
        ref = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    got = [(t, ts, bytes(d)) for t, _, ts, d in _McapFile(p).messages(None)]
    assert got == ref
    seek = [(t, ts, bytes(d)) for t, _, ts, d in _McapFile(p).messages({"/b"}, start_ns=150_000)]
    assert seek == [r for r in ref if r[0] == "/b" and r[1] >= 150_000]
