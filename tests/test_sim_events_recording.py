"""Simulated recordings are written like a real bag and reproduce byte for byte (sim-events)."""

import hashlib

import numpy as np

from evperiscope.sim.simulator import T0_US, Simulator


def _record(path, seed=0, duration=0.06):
    sim = Simulator.from_scenario("hover-2m", seed=seed, duration_s=1.0)
    return sim.run_to_mcap(path, duration_s=duration, progress=False)


def test_recording_reads_back_like_a_real_bag_and_is_byte_identical(tmp_path):
    from evperiscope.io.base import open_source
    from evperiscope.io.ros2 import list_topics, read_camera_info, read_poses

    p1, p2 = tmp_path / "a.mcap", tmp_path / "b.mcap"
    s1 = _record(p1)
    _record(p2)
    assert hashlib.sha256(p1.read_bytes()).digest() == hashlib.sha256(p2.read_bytes()).digest()
    assert (tmp_path / "a.gt.tum").read_bytes() == (tmp_path / "b.gt.tum").read_bytes()
    topics = {t.name for t in list_topics(p1)}
    for name in ("/dvs/events", "/dvs/camera_info", "/ground_truth/T_cam_body", "/uav/vio/odom"):
        assert name in topics
    # events: same count as the summary, sorted, packets of 1-4 ms (not aligned to 5 ms windows)
    with open_source(p1) as src:
        chunks = list(src.chunks())
    ev = np.concatenate(chunks)
    assert ev.shape[0] == s1["n_events"] and np.all(np.diff(ev["t"]) >= 0)
    from mcap.reader import make_reader

    with open(p1, "rb") as f:
        stamps = np.array([m.log_time // 1000 for _, _, m in make_reader(f).iter_messages(topics=["/dvs/events"])])
    gaps = np.diff(stamps)
    assert 0.06e6 / 4000 <= stamps.shape[0] <= 0.06e6 / 1000 + 2
    assert gaps.max() <= 4200 and len(set(((stamps - T0_US) % 5000).tolist())) > 3
    cam = read_camera_info(p1)
    assert cam is not None and cam.model == "fisheye" and abs(cam.fx - 356.660) < 1e-6
    t_us, T = read_poses(p1, "/ground_truth/T_cam_body")
    assert t_us.shape[0] == 12 and abs(T[-1][2, 3] - 2.0) < 0.1
    tum = np.loadtxt(tmp_path / "a.gt.tum")
    assert tum.shape == (12, 8) and np.allclose(tum[:, 0], t_us * 1e-6)


def test_another_seed_gives_another_recording(tmp_path):
    _record(tmp_path / "a.mcap", seed=0, duration=0.02)
    _record(tmp_path / "b.mcap", seed=1, duration=0.02)
    assert (tmp_path / "a.mcap").read_bytes() != (tmp_path / "b.mcap").read_bytes()


def test_cli_overrides_fields_and_geometry(tmp_path):
    import subprocess
    import sys

    from evperiscope.io.ros2 import read_poses

    out = tmp_path / "o.mcap"
    r = subprocess.run([sys.executable, "-m", "evperiscope", "simulate", "hover-2m", "--out", str(out),
                        "--duration", "0.03", "--set", "altitude_m=3.0", "--set", "yaw_deg=-45",
                        "--geometry", "0.2,0.15,0.14,0.127", "--no-progress"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    _, T = read_poses(out, "/ground_truth/T_cam_body")
    assert abs(T[-1][2, 3] - 3.0) < 0.05
    assert abs(np.degrees(np.arctan2(T[-1][1, 0], T[-1][0, 0])) + 45.0) < 2.0
    r = subprocess.run([sys.executable, "-m", "evperiscope", "simulate", "hover-2m", "--out", str(out),
                        "--set", "altitude=3"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "altitude_m" in r.stderr


def test_bench_sim_reports_speed_and_checks_the_baseline_tree(tmp_path):
    import pytest

    from evperiscope.bench import sim as bench
    from evperiscope.errors import InputError

    r = bench.measure("hover-6m", 0.02, seed=0, write=False)
    assert r["events"] > 0 and r["x_rt_cpu"] > 0 and r["off_x_rt_cpu"] > 0 and "write_x_rt_cpu" not in r
    with pytest.raises(InputError, match="baseline"):
        bench.report(seconds=0.02, cases="hover-6m", write=False, seed=0, baseline=str(tmp_path))
