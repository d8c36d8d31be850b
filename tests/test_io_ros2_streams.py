"""Other ROS 2 streams (poses, odometry, images, camera info) and what our MCAP writer produces:
it must open in rosbags' AnyReader and in Rerun's MCAP importer."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from evperiscope.camera import CameraModel, default_camera
from evperiscope.errors import InputError
from evperiscope.events import make_events, rechunk_by_time
from evperiscope.geometry import T_from_pose
from evperiscope.io.ros2 import (McapEventSource, McapWriter, iter_images, list_topics, read_camera_info,
                                 read_odometry, read_poses)

T0 = 1_700_000_000_000_000


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return [T_from_pose(*rng.uniform(-2, 2, 3), *rng.uniform(-0.5, 0.5, 2), rng.uniform(-3, 3)) for _ in range(n)]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A bag with every stream the simulator writes, and what went into it."""
    rng = np.random.default_rng(1)
    p = tmp_path_factory.mktemp("w") / "all.mcap"
    n = 4000
    ev = make_events(rng.integers(0, 640, n), rng.integers(0, 480, n),
                     np.sort(rng.integers(T0, T0 + 100_000, n)), rng.integers(0, 2, n))
    Ts = _poses(8)
    t_pose = [T0 + 12_500 * i for i in range(8)]
    v_lin = rng.normal(size=(8, 3))
    v_ang = rng.normal(size=(8, 3))
    cov = np.diag(np.arange(1, 7, dtype=float))
    depth = rng.uniform(0.5, 9.0, (60, 80)).astype(np.float32)
    depth[3, 4] = np.nan
    depth16 = rng.integers(0, 65535, (60, 80)).astype(np.uint16)
    rgb = rng.integers(0, 256, (60, 80, 3)).astype(np.uint8)
    mono = rng.integers(0, 256, (60, 80)).astype(np.uint8)
    png_rgb = rng.integers(0, 256, (30, 40, 3)).astype(np.uint8)
    ok, png = cv2.imencode(".png", cv2.cvtColor(png_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    cam = default_camera()
    depth_cam = CameraModel(80, 60, np.array([[70.0, 0, 40], [0, 70, 30], [0, 0, 1]]), np.zeros(5), "pinhole",
                            "depth")
    with McapWriter(p) as w:
        w.write_camera_info("/dvs/camera_info", cam, T0)
        w.write_camera_info("/uav/depth/camera_info", depth_cam, T0)
        for pk in rechunk_by_time(ev, 2500):
            w.write_events("/dvs/events", pk, 640, 480)
        for i in range(8):
            w.write_pose("/ground_truth/T_cam_body", t_pose[i], Ts[i], "cam")
            w.write_odometry("/uav/vio/odom", t_pose[i], Ts[i], v_lin[i], v_ang[i], "odom", "uav", pose_cov=cov)
            w.write_twist("/cmd/velocity", t_pose[i], v_lin[i], v_ang[i], "uav_body")
        w.write_image("/uav/depth/image", T0 + 1, depth, "32FC1", "depth")
        w.write_image("/uav/depth/image16", T0 + 2, depth16, "16UC1", "depth")
        w.write_image("/ugv/camera/image", T0 + 3, mono, "mono8", "ugv_cam")
        w.write_image("/ugv/camera/rgb", T0 + 4, rgb, "rgb8", "ugv_cam")
        w.write_compressed_image("/ugv/camera/compressed", T0 + 5, png.tobytes(), "png", "ugv_cam")
    return {"path": p, "ev": ev, "Ts": np.array(Ts), "t_pose": np.array(t_pose), "v_lin": v_lin, "v_ang": v_ang,
            "cov": cov, "depth": depth, "depth16": depth16, "rgb": rgb, "mono": mono, "png_rgb": png_rgb,
            "cam": cam, "depth_cam": depth_cam}


def test_list_topics(written):
    topics = {t.name: (t.msgtype, t.count) for t in list_topics(written["path"])}
    assert topics["/dvs/events"][0] == "dv_ros2_msgs/msg/EventArray"
    assert topics["/ground_truth/T_cam_body"] == ("geometry_msgs/msg/PoseStamped", 8)
    assert topics["/uav/vio/odom"] == ("nav_msgs/msg/Odometry", 8)
    assert topics["/cmd/velocity"] == ("geometry_msgs/msg/TwistStamped", 8)
    assert topics["/ugv/camera/compressed"] == ("sensor_msgs/msg/CompressedImage", 1)
    assert len(topics) == 11


def test_poses_and_odometry(written):
    t, T = read_poses(written["path"], "/ground_truth/T_cam_body")
    np.testing.assert_array_equal(t, written["t_pose"])
    np.testing.assert_allclose(T, written["Ts"], atol=1e-12)
    t2, T2 = read_poses(written["path"], "/uav/vio/odom")  # Odometry pose
    np.testing.assert_allclose(T2, written["Ts"], atol=1e-12)
    odo = read_odometry(written["path"], "/uav/vio/odom")
    np.testing.assert_array_equal(odo["t_us"], written["t_pose"])
    np.testing.assert_allclose(odo["v_lin"], written["v_lin"])
    np.testing.assert_allclose(odo["v_ang"], written["v_ang"])
    np.testing.assert_allclose(odo["pose_cov"][3], written["cov"])
    assert odo["frame_id"] == "odom" and odo["child_frame_id"] == "uav"
    with pytest.raises(InputError, match="expected one of"):
        read_poses(written["path"], "/cmd/velocity")
    with pytest.raises(InputError, match="no topic '/nope'"):
        read_odometry(written["path"], "/nope")


def test_images(written):
    p = written["path"]
    [(t, a, enc)] = list(iter_images(p, "/uav/depth/image"))
    assert (t, enc, a.dtype) == (T0 + 1, "32FC1", np.float32)
    np.testing.assert_array_equal(a, written["depth"])  # NaN included (assert_array_equal treats NaN == NaN)
    [(_, a, enc)] = list(iter_images(p, "/uav/depth/image16"))
    assert enc == "16UC1" and a.dtype == np.uint16
    np.testing.assert_array_equal(a, written["depth16"])
    [(_, a, enc)] = list(iter_images(p, "/ugv/camera/image"))
    assert enc == "mono8"
    np.testing.assert_array_equal(a, written["mono"])
    [(_, a, enc)] = list(iter_images(p, "/ugv/camera/rgb"))
    assert enc == "rgb8" and a.shape == (60, 80, 3)
    np.testing.assert_array_equal(a, written["rgb"])
    [(t, a, enc)] = list(iter_images(p, "/ugv/camera/compressed"))
    assert (t, enc) == (T0 + 5, "rgb8")
    np.testing.assert_array_equal(a, written["png_rgb"])  # PNG is lossless


def test_camera_info(written):
    cam = read_camera_info(written["path"])  # the one next to the event topic
    ref = written["cam"]
    assert cam.model == "fisheye" and (cam.width, cam.height) == (640, 480)
    np.testing.assert_allclose(cam.K, ref.K)
    np.testing.assert_allclose(cam.D, ref.D)
    dc = read_camera_info(written["path"], "/uav/depth/camera_info")
    assert dc.model == "pinhole" and (dc.width, dc.height) == (80, 60)
    np.testing.assert_allclose(dc.K, written["depth_cam"].K)
    with McapEventSource(written["path"]) as src:
        assert src.camera_info().model == "fisheye"


def test_streams_from_db3_written_by_rosbags(tmp_path, ros2_store):
    """Poses, images and camera info from a sqlite3 bag that rosbags wrote with its own serializer."""
    ts = ros2_store
    Ty = ts.types
    Time, Header = Ty["builtin_interfaces/msg/Time"], Ty["std_msgs/msg/Header"]
    bag = tmp_path / "bag"
    Ts = _poses(3, seed=5)
    depth = np.random.default_rng(5).uniform(0, 5, (4, 6)).astype(np.float32)
    with Writer(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        cp = w.add_connection("/gps", "geometry_msgs/msg/PoseStamped", typestore=ts)
        ci = w.add_connection("/depth", "sensor_msgs/msg/Image", typestore=ts)
        cc = w.add_connection("/cam_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        for i, T in enumerate(Ts):
            from evperiscope.geometry import quat_xyzw_from_rot

            q = quat_xyzw_from_rot(T[:3, :3])
            msg = Ty["geometry_msgs/msg/PoseStamped"](
                header=Header(stamp=Time(sec=10 + i, nanosec=500_000), frame_id="world"),
                pose=Ty["geometry_msgs/msg/Pose"](
                    position=Ty["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                    orientation=Ty["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
            w.write(cp, (10 + i) * 10**9, ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
        img = Ty["sensor_msgs/msg/Image"](header=Header(stamp=Time(sec=11, nanosec=0), frame_id="d"), height=4,
                                          width=6, encoding="32FC1", is_bigendian=0, step=24,
                                          data=depth.view(np.uint8).ravel())
        w.write(ci, 11 * 10**9, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
        info = Ty["sensor_msgs/msg/CameraInfo"](
            header=Header(stamp=Time(sec=11, nanosec=0), frame_id="dvs"), height=480, width=640,
            distortion_model="plumb_bob", d=np.array([0.1, -0.05, 0.001, 0.002, 0.0]),
            k=np.array([300.0, 0, 320, 0, 301, 240, 0, 0, 1]), r=np.eye(3).ravel(), p=np.zeros(12),
            binning_x=0, binning_y=0,
            roi=Ty["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        w.write(cc, 11 * 10**9, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
    for path in (bag, next(bag.glob("*.db3"))):
        t, T = read_poses(path, "/gps")
        np.testing.assert_array_equal(t, [10_000_500, 11_000_500, 12_000_500])
        np.testing.assert_allclose(T, np.array(Ts), atol=1e-12)
        [(_, a, enc)] = list(iter_images(path, "/depth"))
        np.testing.assert_array_equal(a, depth)
        cam = read_camera_info(path)
        assert cam.model == "pinhole" and cam.fx == 300.0 and cam.D.size == 5
    with pytest.raises(InputError, match="no event topic"):
        McapEventSource(bag).open()


def test_opens_in_rosbags_anyreader(written):
    want = {"/dvs/events": "dv_ros2_msgs/msg/EventArray", "/uav/vio/odom": "nav_msgs/msg/Odometry",
            "/dvs/camera_info": "sensor_msgs/msg/CameraInfo", "/uav/depth/image": "sensor_msgs/msg/Image"}
    ev = written["ev"]
    got_t = []
    with AnyReader([Path(written["path"])]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for topic, mt in want.items():
            assert types[topic] == mt
        conns = [c for c in reader.connections if c.topic in ("/dvs/events", "/ground_truth/T_cam_body",
                                                               "/dvs/camera_info")]
        poses = []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)  # types come from the schemas we embedded
            if conn.topic == "/dvs/events":
                got_t += [e.ts.sec * 1_000_000 + e.ts.nanosec // 1000 for e in msg.events]
                assert msg.width == 640 and msg.height == 480
            elif conn.topic == "/ground_truth/T_cam_body":
                poses.append([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
            else:
                assert msg.distortion_model == "equidistant"
                np.testing.assert_allclose(np.reshape(msg.k, (3, 3)), written["cam"].K)
    assert got_t == ev["t"].tolist()
    np.testing.assert_allclose(poses, written["Ts"][:, :3, 3])


def _rerun_cli():
    exe = shutil.which("rerun")
    if exe is None:
        cand = Path(sys.executable).with_name("rerun")
        exe = str(cand) if cand.exists() else None
    if exe is None:
        pytest.skip("the rerun command line (rerun-sdk) is not installed")
    return exe


def test_opens_in_rerun_mcap_importer(written, tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "all.rrd"
    proc = subprocess.run([_rerun_cli(), "mcap", "convert", str(written["path"]), "-o", str(rrd)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = RrdReader(str(rrd)).store().summary()
    lines = summary.splitlines()

    def cols(entity):
        return " ".join(line for line in lines if line.startswith(entity + " ") and "static=False" in line)

    assert "Pinhole:image_from_camera" in cols("/dvs/camera_info")
    assert "InstancePoses3D:translations" in cols("/ground_truth/T_cam_body")
    assert "DepthImage:buffer" in cols("/uav/depth/image")
    assert "Image:buffer" in cols("/ugv/camera/rgb")
    assert "EncodedImage:blob" in cols("/ugv/camera/compressed")
    assert "rows=8" in cols("/ground_truth/T_cam_body")
    # the event messages come through as reflected ROS 2 messages
    assert "dv_ros2_msgs.msg.EventArray" in cols("/dvs/events")


def test_schemas_are_ros2msg_with_dependencies(written):
    from mcap.reader import make_reader

    with open(written["path"], "rb") as fh:
        summary = make_reader(fh).get_summary()
    schemas = {s.name: s for s in summary.schemas.values()}
    sep = "=" * 80 + "\n"
    ea = schemas["dv_ros2_msgs/msg/EventArray"]
    assert ea.encoding == "ros2msg"
    text = ea.data.decode()
    main, *deps = text.split(sep)
    assert main.splitlines() == ["std_msgs/Header header", "uint32 height", "uint32 width",
                                 "dv_ros2_msgs/Event[] events"]
    names = sorted(d.splitlines()[0] for d in deps)
    assert names == ["MSG: builtin_interfaces/Time", "MSG: dv_ros2_msgs/Event", "MSG: std_msgs/Header"]
    assert "MSG: dv_ros2_msgs/Event\nuint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity" in text
    ci = schemas["sensor_msgs/msg/CameraInfo"].data.decode()
    assert ci.startswith("std_msgs/Header header\n") and "MSG: sensor_msgs/RegionOfInterest" in ci
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
