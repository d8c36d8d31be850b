"""A simulated run written like a real bag (MCAP + ground-truth TUM), and decay images of its events."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..events import empty_events
from ..geometry import make_T
from .step import T0_US, StepOutput

TOPICS = {
    "events": "/dvs/events", "camera_info": "/dvs/camera_info", "gt_cam_body": "/ground_truth/T_cam_body",
    "gt_uav": "/ground_truth/uav", "gt_ugv": "/ground_truth/ugv", "vio": "/uav/vio/odom",
    "depth": "/uav/depth/image", "depth_info": "/uav/depth/camera_info", "gps": "/uav/gps/pose",
    "cmd": "/cmd/velocity", "gt_intruder": "/ground_truth/intruder", "ugv_image": "/ugv/camera/image",
    "ugv_info": "/ugv/camera/camera_info",
}


def _sample_pose(sample):
    """(t_us or None, T 4x4, v_lin, v_ang, cov) from a sim-flight sensor sample (dataclass or dict)."""
    get = (lambda k, d=None: sample.get(k, d)) if isinstance(sample, dict) else (lambda k, d=None: getattr(sample, k, d))
    T = get("T_world_body")
    if T is None:
        T = get("T_odom_body")
    if T is None:
        T = get("T")
    if T is None:
        p = get("p_world")
        if p is None:
            p = get("p")
        T = make_T(np.eye(3), p) if p is not None else None
    t_us = get("t_us")
    if t_us is None and get("t_s") is not None:
        t_us = T0_US + int(round(get("t_s") * 1e6))
    v = get("v_lin")
    if v is None:
        v = get("v_world", np.zeros(3))
    w = get("v_ang")
    if w is None:
        w = get("omega_body", np.zeros(3))
    cov = get("cov")
    if cov is not None and np.shape(cov) != (6, 6):
        cov = None
    return t_us, T, v, w, cov


def write_step(writer, sim, out: StepOutput, event_packets: list[np.ndarray]) -> None:
    """Write one simulated window's messages (everything but the events' packetization)."""
    cam = sim.camera
    for pkt in event_packets:
        writer.write_events(TOPICS["events"], pkt, cam.width, cam.height, frame_id="dvs",
                            stamp_us=int(pkt["t"][-1]))
    t1 = out.t1_us
    writer.write_pose(TOPICS["gt_cam_body"], t1, out.T_cam_body, "cam")
    writer.write_pose(TOPICS["gt_uav"], t1, out.T_world_uav, "world")
    writer.write_pose(TOPICS["gt_ugv"], t1, out.T_world_ugv, "world")
    if out.T_world_intruder is not None:
        writer.write_pose(TOPICS["gt_intruder"], t1, out.T_world_intruder, "world")
    if out.cmd is not None and not (out.cmd.vx_mps == out.cmd.vy_mps == out.cmd.vz_mps == out.cmd.yaw_rate_radps == 0
                                    and out.cmd.action.value != "none"):
        c = out.cmd
        writer.write_twist(TOPICS["cmd"], t1, (c.vx_mps, c.vy_mps, c.vz_mps), (0.0, 0.0, c.yaw_rate_radps), "uav_body")
    if out.vio is not None:
        t_us, T, v, w, cov = _sample_pose(out.vio)
        if T is not None:
            writer.write_odometry(TOPICS["vio"], int(t_us or t1), T, v, w, "odom", "uav", pose_cov=cov)
    if out.gps is not None:
        t_us, T, _, _, _ = _sample_pose(out.gps)
        if T is not None:
            writer.write_pose(TOPICS["gps"], int(t_us or t1), T, "world")
    if out.depth is not None:
        writer.write_image(TOPICS["depth"], out.depth.t_us, out.depth.image.astype(np.float32), "32FC1", "uav_depth")
        writer.write_camera_info(TOPICS["depth_info"], out.depth.cam, out.depth.t_us, frame_id="uav_depth")
    if out.ugv_image is not None:
        writer.write_image(TOPICS["ugv_image"], out.ugv_image.t_us, out.ugv_image.image, "mono8", "ugv_camera")
        writer.write_camera_info(TOPICS["ugv_info"], out.ugv_image.cam, out.ugv_image.t_us, frame_id="ugv_camera")


def _write_tum(path: Path, t_us: np.ndarray, T: np.ndarray) -> None:
    try:
        from ..io.tum import write_tum
    except ImportError:
        write_tum = None
    if write_tum is not None:
        write_tum(path, t_us, T)
        return
    from ..geometry import quat_xyzw_from_rot

    with open(path, "w") as f:  # conventions.md TUM format
        f.write("# t x y z qx qy qz qw  (T_cam_body ground truth, simulated)\n")
        for ti, Ti in zip(t_us, T):
            q = quat_xyzw_from_rot(Ti[:3, :3])
            x, y, z = Ti[:3, 3]
            f.write(f"{ti * 1e-6:.6f} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def record(sim, path, duration_s: float | None = None, progress: bool = True) -> dict:
    """Run ``sim`` and write ``path`` (.mcap) plus ``path.gt.tum``; returns a summary dict."""
    from ..io.ros2 import McapWriter

    path = Path(path)
    if path.parent and not path.parent.exists():
        raise InputError(f"output directory does not exist: {path.parent}")
    n = sim.n_windows - sim.k
    if duration_s is not None:
        n = min(n, int(math.ceil(duration_s * 1e6 / sim.window_us)))
    pk_rng = np.random.default_rng(sim.seed + 104729)  # packet lengths: independent of the physics
    pending: list[np.ndarray] = []
    next_cut = sim.t_us + int(pk_rng.integers(1000, 4001))
    n_ev = 0
    gt_t, gt_T = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="win", desc=f"simulate {sim.scenario.name}", leave=False)
    wall0 = time.perf_counter()
    with McapWriter(path) as w:
        w.write_camera_info(TOPICS["camera_info"], sim.camera, sim.t_us, frame_id="dvs")
        next_info = sim.t_us + 1_000_000
        for i in range(n):
            out = sim.step()
            if out.events.shape[0]:
                pending.append(out.events)
            packets = []
            while next_cut <= out.t1_us:
                buf = np.concatenate(pending) if len(pending) > 1 else (pending[0] if pending else empty_events(0))
                k = int(np.searchsorted(buf["t"], next_cut, side="left"))
                if k:
                    packets.append(buf[:k])
                pending = [buf[k:]] if k < buf.shape[0] else []
                next_cut += int(pk_rng.integers(1000, 4001))
            n_ev += int(out.events.shape[0])
            write_step(w, sim, out, packets)
            if out.t1_us >= next_info:
                w.write_camera_info(TOPICS["camera_info"], sim.camera, out.t1_us, frame_id="dvs")
                next_info += 1_000_000
            gt_t.append(out.t1_us)
            gt_T.append(out.T_cam_body)
            if bar is not None:
                bar.update(1)
        if pending:
            buf = np.concatenate(pending)
            if buf.shape[0]:
                w.write_events(TOPICS["events"], buf, sim.camera.width, sim.camera.height, frame_id="dvs",
                               stamp_us=int(buf["t"][-1]))
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    tum = path.with_name(path.name[:-5] + ".gt.tum" if path.name.endswith(".mcap") else path.name + ".gt.tum")
    _write_tum(tum, np.asarray(gt_t, dtype=np.int64), np.asarray(gt_T))
    sim_s = n * sim.window_us * 1e-6
    return {"path": str(path), "tum": str(tum), "scenario": sim.scenario.name, "seed": sim.seed,
            "duration_s": sim_s, "n_events": n_ev, "event_rate_mevps": n_ev / max(sim_s, 1e-9) / 1e6,
            "dropped_events": sim.sensor.dropped, "wall_s": wall, "x_realtime": sim_s / max(wall, 1e-9)}


# ---------------------------------------------------------------- decay images

def decay_image(events: np.ndarray, t_end_us: int, width: int, height: int, tau_us: float = 20_000.0) -> np.ndarray:
    """Leaky integrator S(u,v) = sum exp(-(t_end - t) / tau) over events (polarity ignored), float32 HxW."""
    img = np.zeros(width * height, np.float64)
    if events.shape[0]:
        wgt = np.exp(-(t_end_us - events["t"].astype(np.float64)) / tau_us)
        img = np.bincount(events["y"].astype(np.int64) * width + events["x"], weights=wgt, minlength=width * height)
    return img.reshape(height, width).astype(np.float32)


def decay_png(sim, path, t_s: float = 0.5, tau_us: float = 20_000.0, title: str | None = None) -> dict:
    """Simulate ``t_s`` seconds and save the decay image of the last ~5 tau as a PNG (inferno colormap)."""
    import cv2

    keep_us = int(5 * tau_us)
    n = int(math.ceil(t_s * 1e6 / sim.window_us))
    chunks: list[np.ndarray] = []
    for _ in range(n):
        out = sim.step()
        chunks.append(out.events)
        t_lim = out.t1_us - keep_us
        while chunks and (chunks[0].shape[0] == 0 or chunks[0]["t"][-1] < t_lim):
            chunks.pop(0)
    ev = np.concatenate(chunks) if chunks else empty_events(0)
    img = decay_image(ev, sim.t_us, sim.camera.width, sim.camera.height, tau_us)
    nz = img[img > 0]
    hi = float(np.percentile(nz, 99.5)) if nz.size else 1.0
    u8 = np.clip(255 * np.sqrt(img / max(hi, 1e-9)), 0, 255).astype(np.uint8)
    u8 = (u8 // 16) * 17  # 16 levels: small PNGs, no visible loss on a colormap
    rgb = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)
    label = title or f"{sim.scenario.name}  t={t_s:.2f}s  tau={tau_us / 1000:g}ms"
    cv2.putText(rgb, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgb, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise InputError(f"could not write {path}")
    return {"path": str(path), "n_events": int(ev.shape[0]), "t_s": t_s}
