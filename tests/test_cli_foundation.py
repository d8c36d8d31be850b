"""`evperiscope info`, `convert` and `bench io` through evperiscope.cli.main.main([...])."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evperiscope.cli.main import main
from evperiscope.io.hdf5 import Hdf5EventSource, write_hdf5
from evperiscope.io.prophesee import write_raw

from _util import random_events, real_path

_real = real_path


def _events(n, seed, width=640, height=480, t0=1_700_000_000_000_000, span_us=300000):
    return random_events(n, seed, width, height, t0, span_us)


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(err, command):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"evperiscope {command}: error: ")
    assert "Traceback" not in err


# ------------------------------------------------------------------ info on the real files

REAL_CASES = [
    ("ros2_event_camera/test_events_1", ["125,183", "218,291", "2,078", "640 x 480"], 343_474),
    ("ros2_event_camera/test_events_2/test_events_2_0.mcap", ["211,043", "360,223", "346 x 260"], 571_266),
    ("prophesee_raw/evt2_640x480_sparks.raw", ["521,252", "640 x 480"], 521_252),
    ("prophesee_raw/evt3_1280x720_street.raw", ["219,596", "1280 x 720"], 219_596),
    ("dvxplorer_aedat4/dvxplorer_320x240_person.aedat4", ["111,954", "320 x 240", "imu samples  475"], 111_954),
]


@pytest.mark.parametrize("rel,needles,n", REAL_CASES)
def test_info_real_files_print_known_counts(capsys, rel, needles, n):
    p = _real(rel)
    rc, out, err = _run(capsys, "info", p)
    assert rc == 0, err
    for s in needles:
        assert s in out, (s, out)
    rc, out, _ = _run(capsys, "info", p, "--json")
    d = json.loads(out)
    assert rc == 0 and d["n_events"] == n and d["n_on"] + d["n_off"] == n
    assert d["event_rate_hz"] > 0 and d["t_end_us"] > d["t_start_us"]


def test_info_real_db3_triggers_and_topics_json(capsys):
    p = _real("ros2_event_camera/test_events_1")
    rc, out, _ = _run(capsys, "info", p, "--json")
    d = json.loads(out)
    assert d["n_triggers"] == 2_078 and d["encoding"] == "evt3"
    assert d["topics"][0]["name"] == "/event_camera/events" and d["topics"][0]["count"] == 517


# ------------------------------------------------------------------ bad input

def test_info_bad_inputs_one_line_errors(capsys, tmp_path):
    rnd = tmp_path / "random.bin"
    rnd.write_bytes(np.random.default_rng(1).integers(0, 256, 2048, dtype=np.uint8).tobytes().replace(b"%", b"&"))
    for path in (tmp_path / "missing.h5", rnd):
        rc, out, err = _run(capsys, "info", path)
        assert rc == 1 and out == ""
        _one_error_line(err, "info")
    for ext in (".h5", ".raw", ".aedat4", ".mcap"):
        q = tmp_path / f"random{ext}"
        q.write_bytes(rnd.read_bytes())
        rc, _, err = _run(capsys, "info", q)
        assert rc == 1, ext
        _one_error_line(err, "info")


def test_info_unknown_topic_one_line_error(capsys):
    p = _real("prophesee_raw/evt3_1280x720_street.raw")
    a = _real("dvxplorer_aedat4/dvxplorer_320x240_person.aedat4")
    rc, _, err = _run(capsys, "info", a, "--topic", "/no/such/topic")
    assert rc == 1 and "no/such/topic" in err
    _one_error_line(err, "info")
    assert p.exists()


def test_info_truncated_raw_warns_exit0_strict_fails(capsys, tmp_path):
    ev = _events(4000, seed=2, t0=0, span_us=50_000)
    p = tmp_path / "a.raw"
    write_raw(p, ev, 640, 480, "2.0")
    cut = tmp_path / "cut.raw"
    cut.write_bytes(p.read_bytes()[:-4 * 500 - 1])
    rc, out, err = _run(capsys, "info", cut)
    assert rc == 0 and "warning:" in err and "truncated" in err
    n = int(out.split("events")[1].split()[0].replace(",", ""))
    assert 3000 < n < 4000
    rc, out, err = _run(capsys, "info", cut, "--strict")
    assert rc == 1
    _one_error_line(err, "info")


def test_info_out_of_sensor_events_reported(capsys, tmp_path):
    ev = _events(1000, seed=3)
    p = tmp_path / "oob.h5"
    write_hdf5(p, ev, 320, 240)
    inside = int(((ev["x"] < 320) & (ev["y"] < 240)).sum())
    rc, out, err = _run(capsys, "info", p, "--json")
    d = json.loads(out)
    assert rc == 0 and d["n_events"] == inside and d["extra"]["out_of_bounds"] == 1000 - inside
    assert "outside the sensor" in err


# ------------------------------------------------------------------ convert

@pytest.mark.parametrize("ext", [".h5", ".aedat4", ".raw", ".mcap"])
def test_convert_roundtrip_through_every_output(capsys, tmp_path, ext):
    ev = _events(6000, seed=4)
    src = tmp_path / "in.h5"
    write_hdf5(src, ev, 640, 480)
    out = tmp_path / f"out{ext}"
    rc, o, err = _run(capsys, "convert", src, out)
    assert rc == 0, err
    assert "6,000 events" in o
    back = tmp_path / "back.h5"
    rc, _, err = _run(capsys, "convert", out, back)
    assert rc == 0, err
    with Hdf5EventSource(back) as s:
        got = np.concatenate(list(s.chunks()))
        assert (s.width, s.height) == (640, 480)
    np.testing.assert_array_equal(got, ev)


def test_convert_poses_to_tum(capsys, tmp_path):
    pytest.importorskip("evperiscope.io.ros2")
    from evperiscope.geometry import T_from_pose
    from evperiscope.io.ros2 import McapWriter
    from evperiscope.io.tum import read_tum

    rng = np.random.default_rng(5)
    T = np.stack([T_from_pose(*rng.normal(size=3), *rng.uniform(-1, 1, 3)) for _ in range(10)])
    t_us = 1_700_000_000_000_000 + np.arange(10) * 5000
    bag = tmp_path / "poses.mcap"
    with McapWriter(bag) as w:
        for ti, Ti in zip(t_us, T):
            w.write_pose("/ground_truth/T_cam_body", int(ti), Ti, "cam")
    out = tmp_path / "gt.tum"
    rc, o, err = _run(capsys, "convert", bag, out, "--poses", "/ground_truth/T_cam_body")
    assert rc == 0, err and "10 poses" in o
    t2, T2 = read_tum(out)
    np.testing.assert_array_equal(t2, t_us)
    np.testing.assert_allclose(T2, T, atol=1e-6)


def test_convert_bad_arguments_one_line_errors(capsys, tmp_path):
    ev = _events(100, seed=6)
    src = tmp_path / "in.h5"
    write_hdf5(src, ev, 640, 480)
    cases = [
        (src, tmp_path / "out.xyz"),                 # unknown output format
        (src, tmp_path / "out.tum"),                 # TUM needs --poses
        (tmp_path / "missing.h5", tmp_path / "o.h5"),
        (src, tmp_path / "no" / "dir" / "o.h5"),
        (src, src),
    ]
    for a, b in cases:
        rc, out, err = _run(capsys, "convert", a, b)
        assert rc == 1, (a, b)
        _one_error_line(err, "convert")
    rc, _, err = _run(capsys, "convert", src, tmp_path / "o.h5", "--packet-ms", "0")
    assert rc == 1
    _one_error_line(err, "convert")


def test_convert_strict_truncated_fails(capsys, tmp_path):
    ev = _events(4000, seed=7, t0=0, span_us=50_000)
    p = tmp_path / "a.raw"
    write_raw(p, ev, 640, 480, "3.0")
    cut = tmp_path / "cut.raw"
    cut.write_bytes(p.read_bytes()[:-1001])
    rc, _, err = _run(capsys, "convert", cut, tmp_path / "o.h5")
    assert rc == 0 and "warning:" in err
    rc, _, err = _run(capsys, "convert", cut, tmp_path / "o2.h5", "--strict")
    assert rc == 1
    _one_error_line(err, "convert")
    assert not (tmp_path / "o2.h5").exists()  # no half-written output
    keep = tmp_path / "keep.h5"
    keep.write_bytes(b"precious")
    rc, _, err = _run(capsys, "convert", tmp_path / "missing.raw", keep)
    assert rc == 1 and keep.read_bytes() == b"precious"


# ------------------------------------------------------------------ bench io

def test_bench_io_json_reports_every_format(capsys):
    rc, out, err = _run(capsys, "bench", "io", "--json", "--events", "20000", "--repeats", "1", "--no-real")
    assert rc == 0, err
    d = json.loads(out)
    rates = d["data"]["events_per_s"]
    names = " ".join(rates)
    for fmt in ("EventPacket evt3", "EventPacket libcaer_cmp", "EventPacket libcaer", "EventPacket mono",
                "Prophesee EVT2", "Prophesee EVT3", "HDF5", "AEDAT4", "EventArray"):
        assert fmt in names, fmt
    assert all(v > 0 for v in rates.values())
    assert not any("mismatch" in n for n in d["notes"])
    assert d["tables"][0]["columns"] == ["format", "path", "events", "time_s", "Mev_per_s"]
    assert len(d["data"]["peak_MB"]) == 3 and all(v > 0 for v in d["data"]["peak_MB"].values())
