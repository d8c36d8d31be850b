"""ROS 1 bags (.bag): pose topics for --attitude-topic and the ground truth (io.ros1.iter_poses / check_topic,
io.attitude, read_ground_truth, run)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer

from evperiscope.cli.main import main
from evperiscope.errors import InputError
from evperiscope.estimation.attitude import AttitudeLoader, AttitudeTable
from evperiscope.events import rechunk_by_time
from evperiscope.geometry import quat_xyzw_from_rot
from evperiscope.io import ros1
from evperiscope.io.attitude import attitude_pose_stream, attitude_poses
from evperiscope.runtime import GT_TOPIC, read_ground_truth

from _util import random_events, ros1_typestore

W, H = 640, 480
T0_US = 1_700_000_000_000_000
N_POSES = 40  # 100 Hz over 0.4 s


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _known_poses(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps ns (odd sub-microsecond parts), t_us, T (N, 4, 4)): tilted up to ~8 deg, any yaw."""
    rng = np.random.default_rng(seed)
    t_ns = np.array([(T0_US + 10_000 * k) * 1000 + 777 for k in range(N_POSES)], dtype=np.int64)
    T = np.tile(np.eye(4), (N_POSES, 1, 1))
    for k in range(N_POSES):
        T[k, :3, :3] = _rot(*np.radians(rng.uniform([-8, -8, -180], [8, 8, 180])))
        T[k, :3, 3] = rng.uniform(-2, 2, 3) + [0, 0, 5]
    return t_ns, t_ns // 1000, T


def _header(T, seq: int, t_ns: int, frame: str):
    return T["std_msgs/msg/Header"](seq=seq, stamp=T["builtin_interfaces/msg/Time"](
        sec=int(t_ns) // 10**9, nanosec=int(t_ns) % 10**9), frame_id=frame)


def _pose(T, M: np.ndarray):
    q = quat_xyzw_from_rot(M[:3, :3])
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def _odometry(T, seq: int, t_ns: int, M: np.ndarray):
    V3 = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=V3(x=0.0, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=_header(T, seq, t_ns, "odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(T, M), covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _transform(T, seq: int, t_ns: int, M: np.ndarray):
    p = _pose(T, M)
    tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](
        x=p.position.x, y=p.position.y, z=p.position.z), rotation=p.orientation)
    return T["geometry_msgs/msg/TransformStamped"](header=_header(T, seq, t_ns, "odom"), child_frame_id="b",
                                                   transform=tr)


def _event_array(T, seq: int, ev: np.ndarray):
    Time, Ev = T["builtin_interfaces/msg/Time"], T["dvs_msgs/msg/Event"]
    tm = lambda t: Time(sec=int(t) // 10**6, nanosec=(int(t) % 10**6) * 1000)  # noqa: E731
    events = [Ev(x=int(e["x"]), y=int(e["y"]), ts=tm(e["t"]), polarity=bool(e["p"])) for e in ev]
    return T["dvs_msgs/msg/EventArray"](header=_header(T, seq, int(ev["t"][0]) * 1000, "dvs"),
                                        height=H, width=W, events=events)


@pytest.fixture(scope="module")
def pose_bag(tmp_path_factory) -> tuple[Path, dict]:
    """A ROS 1 bag: /dvs/events, /odom (Odometry), /tf_pose (TransformStamped), the ground truth
    (PoseStamped on GT_TOPIC) and /chatter (String); the known poses alongside."""
    store = ros1_typestore()
    T = store.types
    ev = random_events(3000, seed=21, t0=T0_US, span_us=400_000)
    t_ns, t_us, T_odom = _known_poses(1)
    _, _, T_gt = _known_poses(2)
    path = tmp_path_factory.mktemp("ros1poses") / "uav.bag"
    records = []  # (record time ns, topic, msgtype, message)
    for k, pk in enumerate(rechunk_by_time(ev, 20_000)):
        records.append((int(pk["t"].max()) * 1000 + 1, "/dvs/events", "dvs_msgs/msg/EventArray",
                        _event_array(T, k, pk)))
    for k in range(N_POSES):
        rec = int(t_ns[k]) + 2_000_000  # arrival 2 ms after the stamp
        records.append((rec, "/odom", "nav_msgs/msg/Odometry", _odometry(T, k, t_ns[k], T_odom[k])))
        records.append((rec, "/tf_pose", "geometry_msgs/msg/TransformStamped", _transform(T, k, t_ns[k], T_odom[k])))
        records.append((rec, GT_TOPIC, "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](
            header=_header(T, k, t_ns[k], "cam"), pose=_pose(T, T_gt[k]))))
    records.append((T0_US * 1000, "/chatter", "std_msgs/msg/String", T["std_msgs/msg/String"](data="hi")))
    records.sort(key=lambda r: r[0])
    w = Writer(path)
    w.chunk_threshold = 32 * 1024
    with w:
        conns = {}
        for _, topic, msgtype, _ in records:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
        for rec, topic, msgtype, msg in records:
            w.write(conns[topic], rec, store.serialize_ros1(msg, msgtype))
    return path, {"t_us": t_us, "T_odom": T_odom, "T_gt": T_gt}


def test_iter_poses_gives_the_stamps_and_poses_lazily(pose_bag):
    path, known = pose_bag
    it = ros1.iter_poses(path, "/odom")
    t_first, T_first = next(it)  # lazy: one message read
    assert t_first == known["t_us"][0] and T_first.shape == (4, 4)
    got = [(t_first, T_first)] + list(it)
    np.testing.assert_array_equal([t for t, _ in got], known["t_us"])  # header stamp ns // 1000
    np.testing.assert_allclose(np.stack([T for _, T in got]), known["T_odom"], atol=1e-12)
    ts, Ts = ros1.read_poses(path, "/tf_pose")  # TransformStamped gives the same poses
    np.testing.assert_array_equal(ts, known["t_us"])
    np.testing.assert_allclose(Ts, known["T_odom"], atol=1e-12)
    assert ros1.check_topic(path, "/odom") == N_POSES and ros1.check_topic(path, GT_TOPIC) == N_POSES


@pytest.mark.parametrize("background", [False, True])
def test_read_attitude_gives_the_known_gravity(pose_bag, background):
    path, known = pose_bag
    ref = AttitudeTable.from_poses(known["t_us"], known["T_odom"])
    tab = AttitudeLoader(*attitude_pose_stream(path, "/odom")) if background else \
        AttitudeTable.from_poses(*attitude_poses(path, "/odom"))
    if background:
        assert isinstance(tab, AttitudeLoader) and tab.expected == N_POSES
        assert len(tab.wait()) == N_POSES
    else:
        assert isinstance(tab, AttitudeTable)
        np.testing.assert_array_equal(tab.t_us, ref.t_us)
        np.testing.assert_allclose(tab.gravity_body, ref.gravity_body, atol=1e-12)
    for k, t in enumerate(known["t_us"]):
        s = tab.nearest(int(t) + 3000, 4000)
        assert s.t_us == t
        np.testing.assert_allclose(s.gravity_body, ref.gravity_body[k], atol=1e-12)
        R = known["T_odom"][k, :3, :3]
        np.testing.assert_allclose(s.gravity_body, R.T @ [0, 0, -1], atol=1e-12)  # g_body = R^T (0, 0, -1)
    assert tab.nearest(int(known["t_us"][-1]) + 50_000, 4000) is None


def test_missing_or_wrong_pose_topic_is_one_clear_error(pose_bag, tmp_path):
    path, _ = pose_bag
    cases = [("/nope", "no topic '/nope'; available topics: "),
             ("/chatter", "topic /chatter has type 'std_msgs/msg/String', expected one of "),
             ("/dvs/events", "has type 'dvs_msgs/msg/EventArray'")]
    for topic, text in cases:
        for call in (lambda: ros1.check_topic(path, topic), lambda: next(ros1.iter_poses(path, topic)),
                     lambda: attitude_poses(path, topic), lambda: attitude_pose_stream(path, topic)):
            with pytest.raises(InputError) as exc:
                call()
            assert text in str(exc.value) and "\n" not in str(exc.value) and "uav.bag" in str(exc.value)
    not_bag = tmp_path / "x.aedat4"
    not_bag.write_bytes(b"#!AER-DAT4.0\r\n")
    with pytest.raises(InputError, match=r"needs a ROS bag \(\.mcap, \.db3, a bag folder or \.bag\)"):
        attitude_poses(not_bag, "/odom")
    active = tmp_path / "rec.bag.active"  # a ROS 1 bag by its magic
    active.write_bytes(path.read_bytes())
    assert attitude_poses(active, "/odom")[0].shape == (N_POSES,)


def test_ground_truth_topic_of_a_ros1_bag(pose_bag):
    path, known = pose_bag
    gt = read_ground_truth(path)
    assert gt is not None
    np.testing.assert_array_equal(gt[0], known["t_us"])
    np.testing.assert_allclose(gt[1], known["T_gt"], atol=1e-12)
    assert read_ground_truth(path, "/nope") is None


def test_cli_run_with_attitude_topic_and_ground_truth(pose_bag, capsys):
    path, _ = pose_bag
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", str(path), "--attitude-topic", "/odom", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "Traceback" not in err and "rosbag1" in err
    assert "attitude input /odom (40 messages)" in err and "ground truth found" in err, err
    # a recorder's unindexed FILE.bag.active (a ROS 1 bag by its magic): its ground truth is found too
    active = path.with_name("rec.bag.active")
    active.write_bytes(path.read_bytes())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["run", str(active), "--no-progress"]) == 0
    assert "ground truth found" in capsys.readouterr().err
