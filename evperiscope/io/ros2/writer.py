"""A ROS 2 MCAP writer (``ros2msg`` schemas, CDR messages) that rosbags and Rerun open.

EventArray messages are encoded by numpy (byte-identical to rosbags'
serializer); the other messages by rosbags' serializer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ...events import EVENT_DTYPE
from .. import cdr
from .messages import EVENT_ARRAY_TYPES, EVENT_PACKET_TYPE, normalize_type, schema_text, typestore
from .streams import _IMAGE_ENCODINGS


_MAX_STAMP_NS = 2**31 * 1_000_000_000  # builtin_interfaces/Time holds int32 seconds


def _checked_ns(t_ns: int, topic: str) -> int:
    """``t_ns`` when an MCAP log time (unsigned) and a header stamp (int32 seconds) can hold it."""
    t_ns = int(t_ns)
    if not 0 <= t_ns < _MAX_STAMP_NS:
        why = "negative" if t_ns < 0 else f"at or after {_MAX_STAMP_NS // 1000} us (int32 seconds of a ROS 2 Time)"
        raise InputError(f"cannot write {topic} at t = {t_ns // 1000} us into MCAP: time is {why}; "
                         "MCAP log times are unsigned nanoseconds")
    return t_ns


def _time_fields(t_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return int(sec), int(nsec)


class McapWriter:
    """Write a ROS 2 MCAP bag (``ros2msg`` schemas, CDR). Use as a context manager.

    Message log times are the header stamps (``t_us``; for events
    ``stamp_us``, default the packet's first event time). A time MCAP cannot
    hold (negative, or past the int32 seconds of a ROS 2 stamp) is an InputError.
    """

    def __init__(self, path: str | Path, compression: str = "zstd", chunk_size: int = 1 << 20) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        if compression not in ("zstd", "lz4", "none"):
            raise InputError(f"MCAP compression must be zstd, lz4 or none, got {compression!r}")
        try:
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"cannot write {self.path}: {exc.strerror}") from None
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self._w.start(profile="ros2", library="evperiscope")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self._store = typestore()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._w.finish()
            self._fh.close()

    def _channel(self, topic: str, msgtype: str) -> int:
        msgtype = normalize_type(msgtype)
        if topic in self._channels:
            cid, mt = self._channels[topic]
            if mt != msgtype:
                raise InputError(f"topic {topic} already carries {mt}, cannot write {msgtype}")
            return cid
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._w.register_schema(name=msgtype, encoding="ros2msg",
                                                             data=schema_text(msgtype).encode())
        cid = self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype])
        self._channels[topic] = (cid, msgtype)
        return cid

    def write_raw(self, topic: str, msgtype: str, data: bytes, t_ns: int) -> None:
        """One already serialised CDR message (``t_ns``: its log and publish time)."""
        t_ns = _checked_ns(t_ns, topic)
        cid = self._channel(topic, msgtype)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(channel_id=cid, log_time=int(t_ns), data=bytes(data), publish_time=int(t_ns),
                            sequence=seq)

    def _write_obj(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        _checked_ns(t_ns, topic)  # before serialising: the header stamp holds int32 seconds
        self.write_raw(topic, msgtype, bytes(self._store.serialize_cdr(msg, msgtype)), t_ns)

    def _header(self, t_ns: int, frame_id: str):
        T = self._store.types
        sec, nsec = _time_fields(t_ns)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                       frame_id=str(frame_id))

    # ------------------------------------------------------------ events
    def write_events(self, topic: str, events: np.ndarray, width: int, height: int, frame_id: str = "dvs",
                     stamp_us: int | None = None, msgtype: str = "dv_ros2_msgs/msg/EventArray") -> None:
        """One EventArray message (``msgtype``: dv_ros2_msgs / dvs_msgs / prophesee_event_msgs)."""
        msgtype = normalize_type(msgtype)
        if msgtype not in EVENT_ARRAY_TYPES:
            raise InputError(f"write_events writes {', '.join(EVENT_ARRAY_TYPES)}, not {msgtype!r}")
        if events.dtype != EVENT_DTYPE:
            raise InputError("write_events expects an EVENT_DTYPE array")
        if stamp_us is None:
            stamp_us = int(events["t"][0]) if events.shape[0] else 0
        data = cdr.encode_event_array(events, width, height, frame_id, stamp_ns=int(stamp_us) * 1000)
        self.write_raw(topic, msgtype, data, int(stamp_us) * 1000)

    def write_event_packet(self, topic: str, payload, width: int, height: int, encoding: str,
                           time_base_ns: int, stamp_us: int, seq: int | None = None, frame_id: str = "dvs") -> None:
        """One ``event_camera_msgs/EventPacket`` with an already encoded payload."""
        if seq is None:
            seq = self._seq.get(topic, 0)
        data = cdr.encode_event_packet(payload, width, height, encoding, time_base=time_base_ns, seq=seq,
                                       stamp_ns=int(stamp_us) * 1000, frame_id=frame_id)
        self.write_raw(topic, EVENT_PACKET_TYPE, data, int(stamp_us) * 1000)

    # ------------------------------------------------------------ geometry
    def _pose(self, T_in):
        from ...geometry import quat_xyzw_from_rot

        T = np.asarray(T_in, dtype=float).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            raise InputError("pose contains NaN or infinite values")
        q = quat_xyzw_from_rot(T[:3, :3])
        Ty = self._store.types
        return Ty["geometry_msgs/msg/Pose"](
            position=Ty["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=Ty["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                           w=float(q[3])))

    def _twist(self, v_lin, v_ang):
        Ty = self._store.types
        vl = np.asarray(v_lin, dtype=float).reshape(3)
        va = np.asarray(v_ang, dtype=float).reshape(3)
        V = Ty["geometry_msgs/msg/Vector3"]
        return Ty["geometry_msgs/msg/Twist"](linear=V(x=float(vl[0]), y=float(vl[1]), z=float(vl[2])),
                                             angular=V(x=float(va[0]), y=float(va[1]), z=float(va[2])))

    def write_pose(self, topic: str, t_us: int, T, frame_id: str) -> None:
        """``geometry_msgs/PoseStamped`` of a 4x4 transform."""
        mt = "geometry_msgs/msg/PoseStamped"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), pose=self._pose(T))
        self._write_obj(topic, mt, msg, t_ns)

    def write_twist(self, topic: str, t_us: int, v_lin, v_ang, frame_id: str) -> None:
        """``geometry_msgs/TwistStamped``."""
        mt = "geometry_msgs/msg/TwistStamped"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), twist=self._twist(v_lin, v_ang))
        self._write_obj(topic, mt, msg, t_ns)

    def write_odometry(self, topic: str, t_us: int, T, v_lin, v_ang, frame_id: str, child_frame_id: str,
                       pose_cov=None, twist_cov=None) -> None:
        """``nav_msgs/Odometry`` (covariances 6x6, zeros by default)."""
        mt = "nav_msgs/msg/Odometry"
        Ty = self._store.types
        t_ns = int(t_us) * 1000
        pc = np.zeros(36) if pose_cov is None else np.asarray(pose_cov, dtype=np.float64).reshape(36)
        tc = np.zeros(36) if twist_cov is None else np.asarray(twist_cov, dtype=np.float64).reshape(36)
        msg = Ty[mt](header=self._header(t_ns, frame_id), child_frame_id=str(child_frame_id),
                     pose=Ty["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(T), covariance=pc),
                     twist=Ty["geometry_msgs/msg/TwistWithCovariance"](twist=self._twist(v_lin, v_ang),
                                                                       covariance=tc))
        self._write_obj(topic, mt, msg, t_ns)

    # ------------------------------------------------------------ images
    def write_image(self, topic: str, t_us: int, array: np.ndarray, encoding: str, frame_id: str) -> None:
        """``sensor_msgs/Image`` (32FC1, 16UC1, rgb8, mono8, ... little-endian)."""
        if encoding not in _IMAGE_ENCODINGS:
            raise InputError(f"unsupported image encoding {encoding!r} (supported: {', '.join(_IMAGE_ENCODINGS)})")
        dt, ch = _IMAGE_ENCODINGS[encoding]
        a = np.ascontiguousarray(np.asarray(array).astype("<" + dt if dt != "u1" else "u1", copy=False))
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != ch) or (a.ndim == 2 and ch != 1):
            raise InputError(f"image of shape {a.shape} does not match encoding {encoding}")
        h, w = a.shape[:2]
        mt = "sensor_msgs/msg/Image"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), height=h, width=w, encoding=encoding,
                                    is_bigendian=0, step=w * ch * a.dtype.itemsize,
                                    data=a.reshape(-1).view(np.uint8))
        self._write_obj(topic, mt, msg, t_ns)

    def write_compressed_image(self, topic: str, t_us: int, data: bytes, format: str, frame_id: str) -> None:
        """``sensor_msgs/CompressedImage`` (``format`` e.g. "jpeg" or "png")."""
        mt = "sensor_msgs/msg/CompressedImage"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), format=str(format),
                                    data=np.frombuffer(bytes(data), dtype=np.uint8))
        self._write_obj(topic, mt, msg, t_ns)

    def write_camera_info(self, topic: str, cam, t_us: int, frame_id: str = "dvs") -> None:
        """``sensor_msgs/CameraInfo`` of a CameraModel (raw calibration; P = the rectified K_rect)."""
        mt = "sensor_msgs/msg/CameraInfo"
        Ty = self._store.types
        t_ns = int(t_us) * 1000
        if cam.model == "fisheye":
            dm = "equidistant"
        elif cam.D.size > 5:
            dm = "rational_polynomial"
        else:
            dm = "plumb_bob"
        P = np.zeros((3, 4))
        P[:, :3] = cam.K_rect
        roi = Ty["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = Ty[mt](header=self._header(t_ns, frame_id), height=int(cam.height), width=int(cam.width),
                     distortion_model=dm, d=np.asarray(cam.D, dtype=np.float64).copy(),
                     k=cam.K.reshape(9).astype(np.float64), r=np.eye(3).reshape(9), p=P.reshape(12),
                     binning_x=0, binning_y=0, roi=roi)
        self._write_obj(topic, mt, msg, t_ns)
