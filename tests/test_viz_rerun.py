"""Rerun bridge: save .rrd files, read them back with rerun.chunk.RrdReader, check every entity."""

from __future__ import annotations

import math
import urllib.request

import cv2
import numpy as np
import pyarrow as pa
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from evperiscope.camera import default_camera  # noqa: E402
from evperiscope.config import Config  # noqa: E402
from evperiscope.observe import RunInfo  # noqa: E402
from evperiscope.viz import paths as P  # noqa: E402
from evperiscope.viz.rerun_bridge import RerunObserver, covariance_ellipsoid, quad_model_strips  # noqa: E402
from evperiscope.viz.synthetic import ArraySource, synthetic_events, synthetic_frames  # noqa: E402


def rgba(c) -> int:
    r, g, b = c[:3]
    return (r << 24) | (g << 16) | (b << 8) | 255


def read_entities(path) -> dict[str, dict]:
    """entity -> {"static": {component: value}, "rows": [ {component: value, "window": w} ] sorted by window}."""
    out: dict[str, dict] = {}
    for ch in RrdReader(str(path)).store().stream():
        ent = ch.entity_path.lstrip("/")
        d = out.setdefault(ent, {"static": {}, "rows": []})
        rb = ch.to_record_batch()
        cols = {}
        for f in rb.schema:
            if f.name == "rerun.controls.RowId":
                continue
            col = rb.column(f.name)
            if pa.types.is_timestamp(f.type) or pa.types.is_duration(f.type):
                col = col.cast(pa.int64())  # nanoseconds
            cols[f.name] = col.to_pylist()
        for i in range(rb.num_rows):
            row = {k: v[i] for k, v in cols.items()}
            if ch.is_static:
                d["static"].update({k: v for k, v in row.items() if v is not None})
            else:
                d["rows"].append(row)
    for d in out.values():
        d["rows"].sort(key=lambda r: (r.get("window") or 0, r.get("t") or 0))
    return out


@pytest.fixture(scope="module")
def synthetic_rrd(tmp_path_factory):
    cam = default_camera()
    frames = list(synthetic_frames(40, cam, seed=3, lost_between=(25, 32)))
    path = tmp_path_factory.mktemp("viz") / "synthetic.rrd"
    obs = RerunObserver(path, image_every=1, name="synthetic test")
    cfg = Config()
    obs.on_start(RunInfo("synthetic", cam, cfg, has_ground_truth=True))
    for f in frames[:20]:
        obs.on_window(f)
    obs.on_config(frames[20].result.t0_us, cfg.replace(perception={"tau_ms": 7.5}), {})
    for f in frames[20:]:
        obs.on_window(f)
    obs.log_voxels(frames[-1].result.t1_us, np.array([[1.0, 0.0, 0.05], [1.1, 0.0, 0.05], [1.0, 0.1, 0.15]]))
    obs.close()
    return path, frames, cam, read_entities(path)


def test_every_entity_is_present(synthetic_rrd):
    path, frames, cam, ents = synthetic_rrd
    for ent in (P.DECAY, P.MASK, P.CENTROIDS, P.REPROJECTED, P.YAW_ARROW, P.UAV, P.UAV_TRUTH, P.COVARIANCE,
                P.IMAGE, P.CAM, P.UAV_MODEL + "/arms", P.UAV_MODEL + "/props", f"{P.SIGMA}/position",
                f"{P.SIGMA}/attitude", f"{P.SIGMA}/velocity", f"{P.SIGMA}/rate", f"{P.POSITION}/est",
                f"{P.POSITION}/truth", f"{P.ERROR}/position", P.COMMAND, f"{P.TIMING}/stages", P.EVENTS,
                P.LOG_TRACK, P.LOG_TUNING, f"{P.TUNING}/perception/tau_ms", P.TRAJECTORY, P.VOXELS + "/0"):
        assert ent in ents, f"{ent} missing from the recording"
    # the default blueprint travels with the file
    assert RrdReader(str(path)).blueprints(), "no blueprint stored in the .rrd"


def test_images_decode_with_the_right_shape(synthetic_rrd):
    _, frames, cam, ents = synthetic_rrd
    decay_rows = ents[P.DECAY]["rows"]
    mask_rows = ents[P.MASK]["rows"]
    assert len(decay_rows) == len(frames) and len(mask_rows) == len(frames)
    row = decay_rows[5]
    assert row["EncodedImage:media_type"] == ["image/jpeg"]
    img = cv2.imdecode(np.frombuffer(bytes(row["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (cam.height, cam.width, 3)
    # the bright propeller rings of the decay image are where the frame's decay is bright
    d = frames[5].result.decay
    hot = d > 0.5 * d.max()
    assert img[hot].mean() > img[~hot].mean() + 60
    m = cv2.imdecode(np.frombuffer(bytes(mask_rows[5]["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert m.shape == (cam.height, cam.width)
    np.testing.assert_array_equal(m > 0, frames[5].result.mask > 0)  # lossless 1-bit PNG


def _style(ents, ent: str, row: dict, comp: str):
    """A component of a row, else the entity's static value (styles are logged once, static)."""
    return row[comp] if row.get(comp) is not None else ents[ent]["static"].get(comp)


def test_overlay_colours_and_geometry(synthetic_rrd):
    _, frames, cam, ents = synthetic_rrd
    c = ents[P.CENTROIDS]["rows"][10]
    assert _style(ents, P.CENTROIDS, c, "Points2D:colors") == [rgba(P.BLUE)]
    assert c["window"] == 10
    np.testing.assert_allclose(np.array(c["Points2D:positions"]), frames[10].result.raw_centroids, atol=1e-3)
    g = ents[P.REPROJECTED]["rows"][10]
    assert _style(ents, P.REPROJECTED, g, "Points2D:colors") == [rgba(P.GREEN)]
    assert g["Points2D:labels"] == ["FL", "FR", "RR", "RL"]
    np.testing.assert_allclose(np.array(g["Points2D:positions"]), frames[10].result.reprojected, atol=1e-3)
    a = ents[P.YAW_ARROW]["rows"][10]
    assert _style(ents, P.YAW_ARROW, a, "Arrows2D:colors") == [rgba(P.RED)]
    # sizes and draw order travel with the static style: overlays above the mask
    assert ents[P.CENTROIDS]["static"]["Points2D:radii"] == [5.0]
    assert ents[P.YAW_ARROW]["static"]["Arrows2D:draw_order"] > ents[P.CENTROIDS]["static"]["Points2D:draw_order"]
    # arrow: from the rotor centroid along the projection of the body's +X axis
    r = frames[10].result
    T = r.T_cam_body
    uv = cam.project_rectified(np.array([T[:3, 3], T[:3, 3] + T[:3, 0] * 0.2]))
    fwd = uv[1] - uv[0]
    vec = np.array(a["Arrows2D:vectors"][0])
    assert np.dot(vec, fwd) / (np.linalg.norm(vec) * np.linalg.norm(fwd)) > 0.99
    np.testing.assert_allclose(a["Arrows2D:origins"][0], r.ordered_centroids.mean(axis=0), atol=1e-3)
    # windows without a detection: no centroids, no reprojection, no arrow
    lost = ents[P.CENTROIDS]["rows"][28]
    assert lost["window"] == 28 and lost["Points2D:positions"] == []
    assert ents[P.YAW_ARROW]["rows"][28]["Arrows2D:vectors"] == []


def test_pose_covariance_and_series(synthetic_rrd):
    _, frames, cam, ents = synthetic_rrd
    tf = {r["window"]: r for r in ents[P.UAV]["rows"]}
    assert set(tf) == {i for i in range(40) if not 25 <= i < 32}
    T = frames[12].result.T_cam_body
    np.testing.assert_allclose(tf[12]["Transform3D:translation"][0], T[:3, 3], atol=1e-6)
    ell = {r["window"]: r for r in ents[P.COVARIANCE]["rows"] if "Ellipsoids3D:half_sizes" in r}
    half, _ = covariance_ellipsoid(frames[12].result.cov[:3, :3])
    np.testing.assert_allclose(sorted(ell[12]["Ellipsoids3D:half_sizes"][0]), sorted(half), rtol=1e-5)
    assert ell[12]["Ellipsoids3D:centers"][0] == pytest.approx(list(frames[12].result.state[:3]))
    # the ellipsoid is cleared when the covariance disappears
    assert any("Clear:is_recursive" in r for r in ents[P.COVARIANCE]["rows"])
    # 3-sigma half sizes: the eigenvalues of a known covariance
    h, q = covariance_ellipsoid(np.diag([4.0, 1.0, 0.25]))
    assert sorted(h) == pytest.approx([1.5, 3.0, 6.0])
    assert np.linalg.norm(q) == pytest.approx(1.0)
    sig = {r["window"]: r["Scalars:scalars"] for r in ents[f"{P.SIGMA}/position"]["rows"]}
    np.testing.assert_allclose(sig[12], np.sqrt(np.diag(frames[12].result.cov)[:3]), rtol=1e-9)
    att = {r["window"]: r["Scalars:scalars"] for r in ents[f"{P.SIGMA}/attitude"]["rows"]}
    np.testing.assert_allclose(att[12], np.degrees(np.sqrt(np.diag(frames[12].result.cov)[3:6])), rtol=1e-9)
    cmd = {r["window"]: r["Scalars:scalars"] for r in ents[P.COMMAND]["rows"]}
    c = frames[3].command
    assert cmd[3] == pytest.approx([c.vx_mps, c.vy_mps, c.vz_mps, c.yaw_rate_radps])
    tim = ents[f"{P.TIMING}/stages"]
    assert tim["static"]["SeriesLines:names"] == ["decay", "segment", "cluster", "order", "estimate", "total"]
    assert len(tim["rows"]) == 40 and len(tim["rows"][0]["Scalars:scalars"]) == 6
    err = {r["window"]: r["Scalars:scalars"] for r in ents[f"{P.ERROR}/position"]["rows"]}
    assert err[12][3] == pytest.approx(0.0, abs=1e-9)  # synthetic estimate == truth
    # the event-time timeline is a timestamp from the event clock
    t_row = ents[P.EVENTS]["rows"][0]["t"]
    assert t_row == frames[0].result.t1_us * 1000  # ns


def test_static_geometry_and_calibration(synthetic_rrd):
    _, frames, cam, ents = synthetic_rrd
    pin = ents[P.IMAGE]["static"]
    K = np.array(pin["Pinhole:image_from_camera"]).reshape(3, 3).T  # column-major
    np.testing.assert_allclose(K, cam.K_rect, rtol=1e-6)
    assert pin["Pinhole:resolution"] == [[cam.width, cam.height]]
    arms, discs = quad_model_strips(Config().geometry)
    strips = ents[P.UAV_MODEL + "/arms"]["static"]["LineStrips3D:strips"]
    assert len(strips) == 4
    np.testing.assert_allclose(np.array(strips[0]), arms[0], atol=1e-6)
    assert ents[P.UAV_MODEL + "/props"]["static"]["LineStrips3D:labels"] == ["FL", "FR", "RR", "RL"]
    assert not ents[P.IMAGE]["rows"] and not ents[P.UAV_MODEL + "/arms"]["rows"]  # logged once, static


def test_text_logs_and_tuning(synthetic_rrd):
    _, frames, cam, ents = synthetic_rrd
    track = [r["TextLog:text"][0] for r in ents[P.LOG_TRACK]["rows"]]
    assert "track: tracking -> coasting" in track and "track: coasting -> lost" in track
    assert "track: lost -> tracking" in track
    assert "no propeller detection in this window" in track
    tun = ents[P.LOG_TUNING]["rows"]
    assert len(tun) == 1 and "perception.tau_ms 20 -> 7.5" in tun[0]["TextLog:text"][0]
    assert tun[0]["window"] == 19  # on the pipeline's timeline (the window before the change)
    vals = [r["Scalars:scalars"] for r in ents[f"{P.TUNING}/perception/tau_ms"]["rows"]]
    assert vals == [[20.0], [7.5]]
    vox = ents[P.VOXELS + "/0"]["rows"][0]
    assert len(vox["Boxes3D:centers"]) == 3 and np.allclose(vox["Boxes3D:half_sizes"], [[0.05, 0.05, 0.05]])


def test_decay_colour_at_decimated_rates_grey_at_full_rate(tmp_path):
    cam = default_camera()
    frames = list(synthetic_frames(4, cam, seed=5))
    chans = {}
    for every, forced in ((1, None), (2, None), (1, True)):
        path = tmp_path / f"c{every}{forced}.rrd"
        obs = RerunObserver(path, image_every=every, decay_colormap=forced)
        obs.on_start(RunInfo("c", cam, Config()))
        for f in frames:
            obs.on_window(f)
        obs.close()
        blob = bytes(read_entities(path)[P.DECAY]["rows"][0]["EncodedImage:blob"][0])
        img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
        chans[(every, forced)] = 1 if img.ndim == 2 else img.shape[2]
    assert chans == {(1, None): 1, (2, None): 3, (1, True): 3}


def test_command_preview_logs_what_the_controller_would_send(tmp_path):
    """A replay's command series: the PID controller on each window's estimate, following tuned gains."""
    from dataclasses import replace as dc_replace

    from evperiscope.control.controller import VelocityController
    from evperiscope.control.preview import CommandPreview

    cam, cfg = default_camera(), Config()
    frames = [dc_replace(f, command=None) for f in synthetic_frames(12, cam, seed=6)]
    prev, ref = CommandPreview(cfg), VelocityController(cfg.control)
    path = tmp_path / "cmd.rrd"
    obs = RerunObserver(path)
    obs.on_start(RunInfo("cmd", cam, cfg))
    stiffer = cfg.replace(control={"kp_xy": 3.0 * cfg.control.kp_xy})
    want = []
    for i, f in enumerate(frames):
        if i == 6:
            prev.on_config(f.result.t0_us, stiffer, {})
            ref.set_config(stiffer.control)
        f.command = prev.command(f)
        obs.on_window(f)
        c = ref.update(f.result, f.result.t1_us)
        assert f.command == c
        want.append([c.vx_mps, c.vy_mps, c.vz_mps, c.yaw_rate_radps])
    obs.close()
    rows = {r["window"]: r["Scalars:scalars"] for r in read_entities(path)[P.COMMAND]["rows"]}
    np.testing.assert_allclose(np.array([rows[f.result.index] for f in frames]), np.array(want), rtol=1e-12)
    # the stiffer gain changed the planar command (same windows, controller without the change)
    plain = VelocityController(cfg.control)
    base = [plain.update(f.result, f.result.t1_us) for f in frames]
    assert any(abs(base[i].vx_mps - frames[i].command.vx_mps) > 1e-6 for i in range(6, 12))
    assert all(base[i] == frames[i].command for i in range(6))
    # a seek (time going back) restarts the controller: the same command as a fresh one
    again = dc_replace(frames[3], command=None)
    assert prev.command(again) == VelocityController(stiffer.control).update(frames[3].result,
                                                                             frames[3].result.t1_us)


def test_image_decimation(tmp_path):
    cam = default_camera()
    path = tmp_path / "every.rrd"
    obs = RerunObserver(path, image_every=4)
    obs.on_start(RunInfo("decimated", cam, Config()))
    for f in synthetic_frames(18, cam, seed=1):
        obs.on_window(f)
    obs.close()
    ents = read_entities(path)
    assert [r["window"] for r in ents[P.DECAY]["rows"]] == [0, 4, 8, 12, 16]
    assert len(ents[P.UAV]["rows"]) == 18  # poses and series stay at full rate
    assert len(ents[P.EVENTS]["rows"]) == 18


def test_real_pipeline_run_is_recorded(tmp_path):
    from evperiscope.pipeline import Pipeline
    from evperiscope.runtime import Runner

    cam = default_camera()
    ev, gt = synthetic_events(0.6, cam, seed=5)
    path = tmp_path / "pipeline.rrd"
    summ = Runner(ArraySource(ev, cam), Pipeline(Config(), cam), [RerunObserver(path, image_every=3)],
                  ground_truth=gt).run()
    ents = read_entities(path)
    n = summ["windows"]
    assert n >= 115
    assert len(ents[P.EVENTS]["rows"]) == n
    assert len(ents[P.DECAY]["rows"]) == math.ceil(n / 3)
    # the images are real (the pipeline builds them lazily and recycles them: the bridge must take them in time)
    last = ents[P.DECAY]["rows"][-1]
    img = cv2.imdecode(np.frombuffer(bytes(last["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (cam.height, cam.width, 3) and np.count_nonzero(img.max(axis=2) > 120) > 200
    m = cv2.imdecode(np.frombuffer(bytes(ents[P.MASK]["rows"][-1]["EncodedImage:blob"][0]), np.uint8),
                     cv2.IMREAD_GRAYSCALE)
    assert np.count_nonzero(m) > 50
    assert len(ents[P.UAV_TRUTH]["rows"]) == n
    assert summ["valid_poses"] > 0 and len(ents[P.UAV]["rows"]) >= summ["valid_poses"]
    assert ents[f"{P.TIMING}/stages"]["static"]["SeriesLines:names"][-1] == "total"
    # the pipeline's reprojected model points are logged green, detected centroids blue
    greens = [r for r in ents[P.REPROJECTED]["rows"] if r["Points2D:positions"]]
    assert greens and _style(ents, P.REPROJECTED, greens[-1], "Points2D:colors") == [rgba(P.GREEN)]
    blues = [r for r in ents[P.CENTROIDS]["rows"] if r["Points2D:positions"]]
    assert blues and _style(ents, P.CENTROIDS, blues[-1], "Points2D:colors") == [rgba(P.BLUE)]


def test_served_viewer_streams_and_stops(tmp_path):
    from evperiscope.viz.session import build_observers

    cam = default_camera()
    obs = build_observers(rrd=tmp_path / "live.rrd", serve=True, camera=cam, config=Config(), hold=False,
                          image_every=2, name="live test", stream=open("/dev/null", "w"))
    end = obs[-1]
    srv = end.stoppables[0]
    assert srv.host == "127.0.0.1" and srv.url.startswith("http://127.0.0.1:")
    assert "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in srv.url
    with urllib.request.urlopen(srv.url, timeout=10) as f:
        assert f.status == 200 and b"<html" in f.read(2000).lower()
    # every listening socket of the server is on loopback
    ports = _listening_ports(srv.pid)
    assert ports and all(host == "127.0.0.1" for host, _ in ports), ports
    info = RunInfo("live", cam, Config())
    for o in obs:
        o.on_start(info)
    for f in synthetic_frames(6, cam):
        for o in obs:
            o.on_window(f)
    pid = srv.pid
    for o in obs:
        o.close()
    assert not srv.running
    with pytest.raises(ProcessLookupError):
        import os

        os.killpg(pid, 0)  # the whole process group is gone (no orphaned native server)
    assert P.DECAY in read_entities(tmp_path / "live.rrd")


def _listening_ports(pid: int) -> list[tuple[str, int]]:
    """(host, port) of TCP sockets in LISTEN state owned by ``pid`` (Linux /proc)."""
    import os

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if parts[3] == "0A" and parts[9] in inodes:
                host_hex, port_hex = parts[1].split(":")
                if len(host_hex) == 8:
                    host = ".".join(str(int(host_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))
                else:
                    host = "ipv6:" + host_hex
                out.append((host, int(port_hex, 16)))
    return out


def test_view_command(tmp_path, monkeypatch, capsys):
    from evperiscope.cli.main import main
    from evperiscope.viz.launch import open_recording

    cam = default_camera()
    path = tmp_path / "v.rrd"
    obs = RerunObserver(path)
    obs.on_start(RunInfo("v", cam, Config()))
    for f in synthetic_frames(3, cam):
        obs.on_window(f)
    obs.close()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(path)]) == 1
    err = capsys.readouterr().err
    assert "no display" in err and "--web" in err
    assert main(["view", str(tmp_path / "missing.rrd")]) == 1
    (tmp_path / "x.rrd").write_text("not a recording")
    assert main(["view", str(tmp_path / "x.rrd")]) == 1
    assert "not a Rerun recording" in capsys.readouterr().err
    srv = open_recording(path, web=True, wait=False, stream=open("/dev/null", "w"))
    try:
        assert srv.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(srv.url, timeout=10) as f:
            assert f.status == 200
        assert all(h == "127.0.0.1" for h, _ in _listening_ports(srv.pid))
    finally:
        srv.stop()
    assert not srv.running


def _port_open(port: int) -> bool:
    import socket

    with socket.socket() as sk:
        sk.settimeout(0.5)
        return sk.connect_ex(("127.0.0.1", port)) == 0


def test_view_web_stopped_by_sigterm_leaves_no_server(tmp_path):
    """`kill` / `timeout` on `evperiscope view --web` stops the native server too (no orphan)."""
    import re
    import signal
    import subprocess
    import sys
    import time

    cam = default_camera()
    path = tmp_path / "k.rrd"
    obs = RerunObserver(path)
    obs.on_start(RunInfo("k", cam, Config()))
    for f in synthetic_frames(3, cam):
        obs.on_window(f)
    obs.close()
    proc = subprocess.Popen([sys.executable, "-m", "evperiscope", "view", str(path), "--web"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert m, line
        port = int(m.group(1))
        assert _port_open(port)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) != 0
        deadline = time.monotonic() + 10
        while _port_open(port) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _port_open(port), "the rerun web viewer outlived `evperiscope view` after SIGTERM"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_closed_loop_extras_target_ugv_and_voxels(tmp_path):
    from dataclasses import dataclass

    @dataclass
    class Target:
        x_m: float
        y_m: float
        z_m: float
        yaw_rad: float = 0.0

    cam = default_camera()
    path = tmp_path / "extras.rrd"
    obs = RerunObserver(path, image_every=5)
    obs.on_start(RunInfo("extras", cam, Config(), closed_loop=True))
    T_wu = np.eye(4)
    for i, f in enumerate(synthetic_frames(6, cam)):
        T_wu[0, 3] = 0.1 * i
        f.extra = {"target": Target(0.0, 0.0, 1.5 if i < 3 else 1.0), "T_world_ugv": T_wu.copy()}
        if i == 4:
            f.extra["voxels"] = {"centers": np.array([[2.0, 0.0, 0.5]]), "voxel_size_m": 0.2}
        obs.on_window(f)
    obs.close()
    ents = read_entities(path)
    tgt = [r["Scalars:scalars"] for r in ents[f"{P.POSITION}/target"]["rows"]]
    assert tgt[0] == [0.0, 0.0, 1.5] and tgt[-1] == [0.0, 0.0, 1.0] and len(tgt) == 6
    assert len(ents[P.TARGET]["rows"]) == 2  # the 3D marker moves only when the set point changes
    ugv = [r["Transform3D:translation"][0][0] for r in ents[P.UGV]["rows"]]
    assert ugv == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    vox = ents[P.VOXELS + "/0"]["rows"][0]
    assert vox["window"] == 4 and np.allclose(vox["Boxes3D:half_sizes"], [[0.1, 0.1, 0.1]])


def test_small_clocks_use_a_duration_timeline(tmp_path):
    import dataclasses

    cam = default_camera()
    path = tmp_path / "dur.rrd"
    obs = RerunObserver(path, image_every=1, image_thread=False)
    obs.on_start(RunInfo("hdf5-like clock", cam, Config()))
    for f in synthetic_frames(3, cam):
        r = f.result
        f.result = dataclasses.replace(r, t0_us=r.t0_us - 1_700_000_000_000_000, t1_us=r.t1_us - 1_700_000_000_000_000)
        obs.on_window(f)
    obs.close()
    schema_types = set()
    for ch in RrdReader(str(path)).store().stream():
        if ch.entity_path.lstrip("/") in (P.EVENTS, P.DECAY) and not ch.is_static:
            schema_types.add(str(ch.to_record_batch().schema.field("t").type))
    assert schema_types == {"duration[ns]"}
    ents = read_entities(path)
    assert [r["t"] for r in ents[P.EVENTS]["rows"]] == [5_000_000, 10_000_000, 15_000_000]


def test_sparse_decay_path_matches_the_dense_image():
    from evperiscope.events import iter_windows
    from evperiscope.pipeline import Pipeline
    from evperiscope.viz.imaging import decay_u8

    cam = default_camera()
    ev, _ = synthetic_events(0.08, cam, seed=9)
    outs = {}
    for keep in (True, False):
        pl = Pipeline(Config(), cam, keep_images=keep)
        for w in iter_windows(ArraySource(ev, cam).chunks(), 5000):
            r = pl.step(w)
        snap = r._snapshot
        assert hasattr(snap, "idx") == keep  # keep_images=True: a sparse snapshot; else a lazy one
        outs[keep] = (decay_u8(r), r.decay)
    fast, d = outs[True]
    slow = cv2.convertScaleAbs(d, alpha=255.0 / float(d.max()))
    assert fast.shape == (cam.height, cam.width) and fast.dtype == np.uint8
    assert np.abs(fast.astype(int) - slow.astype(int)).max() <= 1
    assert np.abs(outs[False][0].astype(int) - fast.astype(int)).max() <= 1  # dense fallback, same pixels
    assert np.count_nonzero(fast) > 100


def test_trajectories_are_batched_rows_with_a_static_style(synthetic_rrd):
    _, frames, cam, ents = synthetic_rrd
    est = ents[P.TRAJECTORY]
    assert est["static"]["LineStrips3D:colors"] == [rgba(P.ESTIMATE)]
    assert [r["window"] for r in est["rows"]] == [10, 20, 30]  # every 10 windows
    strip = np.array(est["rows"][1]["LineStrips3D:strips"][0])
    pos = [f.result.T_cam_body[:3, 3] for f in frames[:21] if f.result.T_cam_body is not None]
    np.testing.assert_allclose(strip, np.array(pos), atol=1e-5)  # the trail up to that window
    assert ents[P.TRAJECTORY_TRUTH]["static"]["LineStrips3D:colors"] == [rgba(P.TRUTH)]
