"""Runner and RunControl over an in-memory source; the run command on a simulated MCAP."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from evperiscope.sim.synthetic import PropellerEvents
from evperiscope.config import Config
from evperiscope.events import rechunk_by_time
from evperiscope.geometry import T_from_pose
from evperiscope.io.base import EventSource, SourceInfo
from evperiscope.observe import Observer
from evperiscope.pipeline import Pipeline
from evperiscope.runtime import RunControl, Runner, truth_lookup

T0 = 1_700_000_000_000_000
POSE = T_from_pose(0.05, -0.02, 1.5, 0.0, 0.0, 0.4)


class MemorySource(EventSource):
    format = "memory"

    def __init__(self, events):
        super().__init__("memory")
        self.events = events
        self.width, self.height = 640, 480
        self.opened = 0

    def open(self):
        self.opened += 1

    def chunks(self, t_start_us=None, t_end_us=None):
        ev = self.events
        t = ev["t"]
        a = 0 if t_start_us is None else int(np.searchsorted(t, t_start_us))
        b = len(ev) if t_end_us is None else int(np.searchsorted(t, t_end_us))
        yield from rechunk_by_time(ev[a:b], 3000)  # packets not aligned to the 5 ms windows

    def info(self):
        return SourceInfo("memory", "memory", 640, 480, int(self.events["t"][0]), int(self.events["t"][-1]) + 1,
                          len(self.events))


@pytest.fixture(scope="module")
def events():
    gen = PropellerEvents(rate_ev_s=1e6, seed=11)
    chunks = [gen.events(T0 + k * 5000, T0 + (k + 1) * 5000, POSE) for k in range(300)]
    return np.concatenate(chunks)


class Recorder(Observer):
    def __init__(self):
        self.frames, self.logs, self.configs, self.started, self.closed = [], [], [], 0, 0

    def on_start(self, info):
        self.started += 1

    def on_window(self, frame):
        self.frames.append(frame)

    def on_log(self, t_us, level, text):
        self.logs.append((t_us, level, text))

    def on_config(self, t_us, config, changed):
        self.configs.append((t_us, changed))

    def close(self):
        self.closed += 1


def test_runner_feeds_observers_every_window_with_ground_truth(events):
    rec = Recorder()
    gt = (np.arange(T0, T0 + 1_500_000, 5000, dtype=np.int64), np.repeat(POSE[None], 300, axis=0))
    src = MemorySource(events)
    summary = Runner(src, Pipeline(), [rec], ground_truth=gt).run()
    assert rec.started == 1 and rec.closed == 1 and src.opened == 1
    assert summary["windows"] == len(rec.frames) == 300
    idx = [f.window.index for f in rec.frames]
    assert idx == list(range(300))
    assert all(f.truth_T_cam_body is not None for f in rec.frames)
    assert summary["valid_fraction"] > 0.85  # acquisition takes the first ~25 windows
    assert any("tracking" in text for _, _, text in rec.logs)
    last = rec.frames[-1].result
    assert np.allclose(last.T_cam_body[:3, 3], POSE[:3, 3], atol=0.03)


def test_run_control_pause_step_config_and_seek_from_another_thread(events):
    rec = Recorder()
    ctl = RunControl(paused=True)
    runner = Runner(MemorySource(events), Pipeline(), [rec], control=ctl)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    time.sleep(0.3)
    assert len(rec.frames) == 0 and ctl.paused  # paused: nothing processed
    for _ in range(3):
        ctl.step_once()
    deadline = time.time() + 10
    while len(rec.frames) < 3 and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    assert len(rec.frames) == 3
    ctl.submit_config(Config().replace(perception={"tau_ms": 15.0}))
    ctl.step_once()
    deadline = time.time() + 10  # its own wait: the first steps may have used most of the first one (cold, loaded)
    while len(rec.frames) < 4 and time.time() < deadline:
        time.sleep(0.01)
    assert rec.configs and "perception.tau_ms" in rec.configs[0][1]
    ctl.seek(T0 + 1_000_000)
    ctl.resume()
    th.join(timeout=30)
    assert not th.is_alive()
    starts = [f.window.t0_us for f in rec.frames]
    assert T0 + 1_000_000 in starts  # the seek restarted the windows there
    assert rec.frames[-1].window.t1_us == T0 + 1_500_000


def test_a_step_requested_with_a_seek_lands_after_the_seek(events):
    rec = Recorder()
    ctl = RunControl(paused=True)
    runner = Runner(MemorySource(events), Pipeline(), [rec], control=ctl)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    time.sleep(0.2)
    target = T0 + 700_000
    ctl.seek(target)  # both requested while paused, before the loop wakes up
    ctl.step_once()
    deadline = time.time() + 10
    while not rec.frames and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    ctl.stop()
    th.join(timeout=10)
    assert len(rec.frames) == 1
    assert rec.frames[0].window.t0_us == target  # not one window of the old position first


def test_realtime_pacing_follows_the_speed(events):
    short = events[events["t"] < T0 + 200_000]
    ctl = RunControl(speed=2.0)
    t = time.perf_counter()
    Runner(MemorySource(short), Pipeline(), [], control=ctl, realtime=True).run()
    wall = time.perf_counter() - t
    assert 0.08 < wall < 2.0  # 0.2 s of data at 2x: about 0.1 s


def test_truth_lookup_nearest_within_tolerance():
    ts = np.array([0, 10_000, 20_000], dtype=np.int64)
    Ts = np.stack([np.eye(4) * (i + 1) for i in range(3)])
    assert truth_lookup((ts, Ts), 11_000)[0, 0] == 2
    assert truth_lookup((ts, Ts), 100_000) is None
    assert truth_lookup(None, 0) is None


def test_run_command_exports_tum_and_centroids(tmp_path):
    sim_mod = pytest.importorskip("evperiscope.sim.simulator")
    from evperiscope.cli.main import main
    from evperiscope.io.tum import read_tum

    mcap = tmp_path / "h.mcap"
    sim = sim_mod.Simulator.from_scenario("hover-2m", seed=2, duration_s=0.6)
    sim.run_to_mcap(mcap, progress=False)
    tum, csv = tmp_path / "est.txt", tmp_path / "c.csv"
    assert main(["run", str(mcap), "--export-tum", str(tum), "--export-centroids", str(csv), "--no-progress"]) == 0
    t, T = read_tum(tum)
    assert len(t) > 90 and np.all(np.isfinite(T))
    gt_t, gt_T = read_tum(mcap.with_suffix(".gt.tum"))
    j = np.searchsorted(gt_t, t[-1])
    assert np.linalg.norm(T[-1][:3, 3] - gt_T[min(j, len(gt_t) - 1)][:3, 3]) < 0.1
    lines = csv.read_text().splitlines()
    assert lines[0] == "t_s,u0,v0,u1,v1,u2,v2,u3,v3" and len(lines) == 121
    # detection only with two rotors: no pose, two clusters
    assert main(["run", str(mcap), "--rotors", "2", "--export-centroids", str(csv), "--no-progress"]) == 0
    assert csv.read_text().splitlines()[0] == "t_s,u0,v0,u1,v1"
    assert main(["run", str(tmp_path / "missing.mcap")]) == 1


def test_ground_truth_prefers_the_sidecar_and_falls_back_to_the_topic(tmp_path):
    from evperiscope.io.ros2 import McapWriter
    from evperiscope.io.tum import write_tum
    from evperiscope.runtime import GT_TOPIC, gt_sidecar, read_ground_truth

    bag = tmp_path / "r.mcap"
    t_us = np.arange(5, dtype=np.int64) * 10_000
    T_topic = np.stack([T_from_pose(0.0, 0.1 * i, 1.0 + 0.1 * i, 0.0, 0.02 * i, 0.3 * i) for i in range(5)])
    with McapWriter(bag) as w:
        for t, T in zip(t_us, T_topic):
            w.write_pose(GT_TOPIC, int(t), T, frame_id="cam")
    ts, Ts = read_ground_truth(bag)  # no sidecar: the topic
    np.testing.assert_array_equal(ts, t_us)
    np.testing.assert_allclose(Ts, T_topic, atol=1e-12)

    T_side = T_topic.copy()
    T_side[:, 2, 3] += 5.0  # distinguishable from the topic
    write_tum(gt_sidecar(bag), t_us, T_side)
    assert gt_sidecar(bag).name == "r.gt.tum"
    ts, Ts = read_ground_truth(bag)
    np.testing.assert_allclose(Ts[:, 2, 3], T_side[:, 2, 3], atol=1e-6)
    # another topic is never answered from the sidecar
    assert read_ground_truth(bag, topic="/ground_truth/other") is None

    gt_sidecar(bag).write_text("not a trajectory\n")  # a broken sidecar: back to the topic
    ts, Ts = read_ground_truth(bag)
    np.testing.assert_allclose(Ts, T_topic, atol=1e-12)


def test_run_on_a_smaller_sensor_says_the_default_model_was_scaled(capsys, tmp_path):
    """A 346 x 260 DAVIS bag without --calib: the run goes on with the default model scaled to the sensor,
    and the header says so (a field user then knows to give --calib); with a wrong --calib, one error line."""
    from _util import real_path

    from evperiscope.cli.main import main

    bag = real_path("ros2_event_camera/test_events_2/test_events_2_0.mcap")
    assert main(["run", str(bag), "--detect-only", "--rotors", "2", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "scaled from 640x480 to the sensor's 346x260" in err and "give --calib" in err
    assert "200 windows" in err
    # the DVXplorer's own 640 x 480 calibration given for this bag: one clear error line, exit 1
    from evperiscope.camera import default_camera, write_opencv_xml

    calib = tmp_path / "dvx.xml"
    write_opencv_xml(default_camera(), calib)
    assert main(["run", str(bag), "--calib", str(calib), "--detect-only", "--no-progress"]) == 1
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "calibration is 640x480 but the recording's sensor is 346x260" in lines[0]


WARM_KERNELS = {"fastdecay": ["_kernel"], "cluster": ["_kmeanspp", "_lloyd4"], "rim": ["_rim_fit"],
                "ekf": ["_full_update", "_gravity_update", "_predict"], "ordering": ["_associate_perm"],
                "tracker": ["_valid_pairs"]}


def test_warm_up_loads_every_kernel_in_a_fresh_process():
    """In a fresh interpreter nothing is compiled; after warm_up the kernels of the decay, k-means++ /
    Lloyd, the rim fit, the tracker, the association, the EKF update and the attitude update are."""
    import json
    import subprocess
    import sys

    code = (
        "import json\n"
        "from evperiscope.pipeline import Pipeline\n"
        "from evperiscope.runtime import warm_up\n"
        "from evperiscope.perception import fastdecay, cluster, rim, tracker\n"
        "from evperiscope.estimation import ekf, ordering\n"
        f"K = {WARM_KERNELS!r}\n"
        "mods = dict(fastdecay=fastdecay, cluster=cluster, rim=rim, tracker=tracker, ekf=ekf, ordering=ordering)\n"
        "count = lambda: {m + '.' + f: len(getattr(mods[m], f).signatures) for m, fs in K.items() for f in fs}\n"
        "pl = Pipeline()\n"
        "before = count()\n"
        "warm_up(pl)\n"
        "print(json.dumps({'before': before, 'after': count()}))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert all(v == 0 for v in d["before"].values()), d["before"]
    assert all(v >= 1 for v in d["after"].values()), d["after"]


def test_warm_up_leaves_the_pipeline_alone_and_runner_warms_only_when_it_matters(events):
    """The pipeline's outputs are the same with and without warm_up; Runner warms up for a real-time replay
    (and says so in the log), not for a plain replay, and never with warm=False."""
    from evperiscope.events import iter_windows
    from evperiscope.runtime import warm_up

    a, b = Pipeline(), Pipeline()
    assert warm_up(a) > 0
    n_valid = 0
    for w in iter_windows(rechunk_by_time(events[events["t"] < T0 + 150_000], 3000), 5000, t0_us=T0):
        ra, rb = a.step(w), b.step(w)
        assert ra.track_state == rb.track_state and ra.threshold == rb.threshold
        np.testing.assert_array_equal(ra.raw_centroids, rb.raw_centroids)
        assert (ra.state is None) == (rb.state is None)
        if ra.state is not None:
            np.testing.assert_array_equal(ra.state, rb.state)
            n_valid += 1
    assert n_valid > 5  # the comparison reached tracking
    short = events[events["t"] < T0 + 20_000]
    for realtime, warm, expect in ((True, None, True), (False, None, False), (True, False, False)):
        rec = Recorder()
        Runner(MemorySource(short), Pipeline(), [rec], realtime=realtime, warm=warm).run()
        assert any("warmed up" in text for _, _, text in rec.logs) == expect, (realtime, warm, rec.logs)


def test_a_config_submitted_before_a_step_applies_to_the_stepped_window():
    """Paused, a config then a single step arrive before the run loop wakes: wait_turn hands the config
    over first (False), then grants the step (True), so the stepped window already uses the new config."""
    ctl = RunControl(paused=True)
    cfg = Config().replace(perception={"tau_ms": 15.0})
    ctl.submit_config(cfg)
    ctl.step_once()
    assert ctl.wait_turn() is False
    assert ctl.take_config() is cfg
    assert ctl.wait_turn() is True  # the step


def test_run_stats_timings_stay_bounded_on_a_long_run():
    """A live run's per-stage timings: exact median below the cap, a bounded sample above it."""
    import numpy as np

    from evperiscope.runtime.runner import _Reservoir

    short = _Reservoir(cap=1000)
    vals = np.random.default_rng(1).exponential(1.0, 999)
    for v in vals:
        short.add(float(v))
    assert short.median() == float(np.median(vals))
    long = _Reservoir(cap=1000)
    vals = np.random.default_rng(2).exponential(1.0, 50_000)
    for v in vals:
        long.add(float(v))
    assert long.n == 50_000 and long.values.shape == (1000,)
    assert abs(long.median() - np.log(2)) < 0.1  # the exponential's median, from the sample
