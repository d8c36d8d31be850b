"""Camera model, calibration files and the per-pixel undistortion table.

The event camera is described by :class:`CameraModel` (OpenCV conventions,
pixel coordinates ``(u, v)`` = (column, row)). Two projection spaces exist:

* **raw** pixels: where the sensor reports events (lens distortion applied);
* **rectified** pixels: an ideal pinhole with :attr:`CameraModel.K_rect`
  (OpenCV's new camera matrix with alpha/balance = 0). The pipeline works here,
  after undistorting each event through :meth:`CameraModel.undistort_table`.

Calibrations are read from OpenCV FileStorage XML/YAML (the camera node may
have any name: it is the child holding ``camera_matrix``), from ROS
``camera_info`` YAML files and from ``sensor_msgs/CameraInfo`` fields.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CalibrationError
from .events import MAX_SENSOR_PX

DVXPLORER_MICRO_K = ((356.660, 0.0, 304.838), (0.0, 356.958, 211.372), (0.0, 0.0, 1.0))
DVXPLORER_MICRO_D = (-0.0822, 0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """An OpenCV pinhole or fisheye camera.

    ``K`` is the 3x3 camera matrix (px); ``D`` the distortion coefficients
    (pinhole: 4, 5, 8, 12 or 14 of OpenCV's radial-tangential model; fisheye:
    k1..k4); ``model`` is ``"pinhole"`` or ``"fisheye"``.
    """

    width: int = 640
    height: int = 480
    K: np.ndarray = field(default_factory=lambda: np.array(DVXPLORER_MICRO_K))
    D: np.ndarray = field(default_factory=lambda: np.array(DVXPLORER_MICRO_D))
    model: str = "fisheye"
    name: str = "DVXplorerMicro"

    def __post_init__(self) -> None:
        K = _numbers(self.K, "camera_matrix", (9,)).reshape(3, 3)
        D = _numbers(self.D, "distortion_coefficients")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "width", _image_size(self.width, "image_width"))
        object.__setattr__(self, "height", _image_size(self.height, "image_height"))
        if self.model not in ("pinhole", "fisheye"):
            raise CalibrationError(f"camera model must be 'pinhole' or 'fisheye', got {self.model!r}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(D))):
            raise CalibrationError("calibration contains NaN or infinite values")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if np.any(np.abs(K[[1, 2, 2], [0, 0, 1]]) > 1e-9) or abs(K[2, 2] - 1.0) > 1e-9:
            raise CalibrationError("camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got "
                                   f"{K.tolist()}")
        if self.model == "fisheye" and D.size != 4:
            raise CalibrationError(f"fisheye model needs 4 coefficients, got {D.size}")
        if self.model == "pinhole" and D.size not in (0, 4, 5, 8, 12, 14):
            raise CalibrationError(f"pinhole model needs 4, 5, 8, 12 or 14 coefficients, got {D.size}")

    # ------------------------------------------------------------ intrinsics
    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.D != 0))

    @functools.cached_property
    def K_rect(self) -> np.ndarray:
        """Rectified pinhole matrix (alpha / balance 0: only valid pixels)."""
        import cv2

        if not self.is_distorted:
            return self.K.copy()
        size = (self.width, self.height)
        if self.model == "fisheye":
            K_new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                self.K, self.D.reshape(4, 1), size, np.eye(3), balance=0.0)
        else:
            K_new, _ = cv2.getOptimalNewCameraMatrix(self.K, self.D, size, 0.0, size)
        return np.asarray(K_new, dtype=np.float64)

    # ------------------------------------------------------------ projection
    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """Raw (distorted) pixel coordinates (N, 2) of camera-frame points (N, 3).

        Points at or behind the optical centre give NaN.
        """
        pts = np.asarray(pts_cam, dtype=np.float64).reshape(-1, 3)
        z = pts[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = pts[:, 0] / z
            b = pts[:, 1] / z
        xd, yd = self._distort(a, b)
        uv = np.stack([self.fx * xd + self.K[0, 1] * yd + self.cx, self.fy * yd + self.cy], axis=1)
        uv[z <= 1e-9] = np.nan
        return uv

    def project_rectified(self, pts_cam: np.ndarray) -> np.ndarray:
        """Rectified pixel coordinates (N, 2) of camera-frame points (N, 3)."""
        pts = np.asarray(pts_cam, dtype=np.float64).reshape(-1, 3)
        K = self.K_rect
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 2],
                           K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]], axis=1)
        uv[pts[:, 2] <= 1e-9] = np.nan
        return uv

    def _distort(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        D = self.D
        if not self.is_distorted:
            return a, b
        if self.model == "fisheye":
            r = np.hypot(a, b)
            th = np.arctan(r)
            th2 = th * th
            thd = th * (1 + D[0] * th2 + D[1] * th2**2 + D[2] * th2**3 + D[3] * th2**4)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(r > 1e-12, thd / r, 1.0)
            return a * s, b * s
        import cv2

        pts = np.stack([a, b, np.ones_like(a)], axis=1)
        ok = np.all(np.isfinite(pts), axis=1)
        out = np.full((a.shape[0], 2), np.nan)
        if ok.any():
            proj, _ = cv2.projectPoints(pts[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.eye(3), D)
            out[ok] = proj.reshape(-1, 2)
        return out[:, 0], out[:, 1]

    def undistort_pixels(self, uv_raw: np.ndarray) -> np.ndarray:
        """Rectified coordinates (N, 2) of raw pixel coordinates (N, 2)."""
        import cv2

        uv = np.asarray(uv_raw, dtype=np.float64).reshape(-1, 1, 2)
        if not self.is_distorted:
            return uv.reshape(-1, 2).copy()
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(uv, self.K, self.D.reshape(4, 1), R=np.eye(3), P=self.K_rect)
        else:
            out = cv2.undistortPoints(uv, self.K, self.D, R=np.eye(3), P=self.K_rect)
        return out.reshape(-1, 2)

    @functools.cached_property
    def undistort_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel lookup (built once): ``(u_rect, v_rect)`` int16 arrays of shape (H, W).

        Each raw pixel maps to its rounded rectified pixel, or -1 when that falls
        outside the rectified image (the original pipeline's table).
        """
        vv, uu = np.mgrid[0:self.height, 0:self.width]
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
        rect = np.rint(self.undistort_pixels(uv))
        ok = ((rect[:, 0] >= 0) & (rect[:, 0] < self.width) & (rect[:, 1] >= 0) & (rect[:, 1] < self.height)
              & np.all(np.isfinite(rect), axis=1))
        u_r = np.where(ok, rect[:, 0], -1).astype(np.int16).reshape(self.height, self.width)
        v_r = np.where(ok, rect[:, 1], -1).astype(np.int16).reshape(self.height, self.width)
        u_r.setflags(write=False)
        v_r.setflags(write=False)
        return u_r, v_r

    def undistort_events(self, ev: np.ndarray) -> np.ndarray:
        """Events moved to rectified pixels through the lookup table (invalid ones dropped)."""
        if not self.is_distorted or ev.shape[0] == 0:
            return ev
        u_r, v_r = self.undistort_table
        x = ev["x"].astype(np.intp)
        y = ev["y"].astype(np.intp)
        ok = (x < self.width) & (y < self.height)
        if not ok.all():
            ev, x, y = ev[ok], x[ok], y[ok]
        nu = u_r[y, x]
        nv = v_r[y, x]
        good = nu >= 0
        out = ev[good].copy()
        out["x"] = nu[good]
        out["y"] = nv[good]
        return out

    def with_size(self, width: int, height: int) -> "CameraModel":
        """Same intrinsics, scaled to another image size."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return CameraModel(width, height, K, self.D, self.model, self.name)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "D": self.D.tolist(),
                "model": self.model, "name": self.name}


def _numbers(values, name: str, counts: tuple[int, ...] | None = None) -> np.ndarray:
    """``values`` as a flat float64 array, refusing text, booleans and (with ``counts``) other lengths."""
    try:
        a = np.asarray(values)
        if a.ndim == 0 or (a.dtype.kind not in "iuf" and a.size):
            raise TypeError
        if a.dtype.kind == "O" or isinstance(values, (list, tuple)):
            items = np.asarray(values, dtype=object).ravel()
            if any(isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number)) for v in items):
                raise TypeError
        a = a.astype(np.float64).ravel()
    except (TypeError, ValueError):
        raise CalibrationError(f"{name} must be a list of numbers, got {values!r}"[:200]) from None
    if counts is not None and a.size not in counts:
        raise CalibrationError(f"{name} must hold {' or '.join(map(str, counts))} numbers, got {a.size}")
    return a


def _image_size(v, name: str) -> int:
    """An image width / height: a positive integer up to MAX_SENSOR_PX (an integral float is accepted)."""
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
    if not ok or not np.isfinite(v) or v != int(v) or not 0 < v <= MAX_SENSOR_PX:
        raise CalibrationError(f"{name} must be an integer in 1..{MAX_SENSOR_PX}, got {v!r}")
    return int(v)


def default_camera() -> CameraModel:
    """The real DVXplorer Micro calibration (facts.md)."""
    return CameraModel()


# ---------------------------------------------------------------- loading

def load_calibration(path: str | Path) -> CameraModel:
    """Read an OpenCV FileStorage XML/YAML or a ROS camera_info YAML file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    text = path.read_text(errors="replace")
    try:
        if path.suffix.lower() in (".yaml", ".yml") and "%YAML" not in text[:20] and "camera_matrix" in text:
            return _from_ros_yaml(path, text)
        return _from_opencv_storage(path)
    except CalibrationError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise CalibrationError(f"{path}: {exc}") from None


def _from_opencv_storage(path: Path) -> CameraModel:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # malformed XML (OpenCV 5 raises SystemError wrapping cv2.error)
        cause = exc.__cause__ or exc.__context__ or exc
        detail = (str(cause).strip().splitlines() or [type(cause).__name__])[-1]
        raise CalibrationError(f"{path}: not a readable OpenCV calibration file ({detail})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV calibration file")
    try:
        root = fs.root()
        node = root if not root.getNode("camera_matrix").empty() else None
        if node is None:
            for key in root.keys():
                child = root.getNode(key)
                if child.isMap() and not child.getNode("camera_matrix").empty():
                    node = child
                    break
        if node is None:
            raise CalibrationError(f"{path}: no camera node (a child holding 'camera_matrix') in the calibration")
        K = _mat_node(node, "camera_matrix", path)
        if K is None:
            raise CalibrationError(f"{path}: camera_matrix is not a 3x3 matrix")
        D = _mat_node(node, "distortion_coefficients", path)
        D = np.zeros(4) if D is None else D
        width = _num_node(node, "image_width", root, path, 640)
        height = _num_node(node, "image_height", root, path, 480)
        fish = _num_node(root, "use_fisheye_model", node, path, 0)
        if fish not in (0, 1):
            raise CalibrationError(f"{path}: use_fisheye_model must be 0 or 1, got {fish!r}")
        use_fisheye = fish == 1
        name = node.name() if node is not root else path.stem
    finally:
        fs.release()
    K = _numbers(K, "camera_matrix", (9,))
    D = _numbers(D, "distortion_coefficients")
    width, height = _image_size(width, "image_width"), _image_size(height, "image_height")
    if use_fisheye:
        D = np.pad(D, (0, max(0, 4 - D.size)))[:4] if D.size <= 4 else D[:4]
    return CameraModel(width, height, K, D, "fisheye" if use_fisheye else "pinhole", name)


def _mat_node(node, key: str, path: Path):
    """The matrix under ``key`` (None when absent); a node that is not a numeric matrix is an error."""
    import cv2

    n = node.getNode(key)
    if n.empty():
        return None
    try:
        m = n.mat()
    except (cv2.error, SystemError):
        m = None
    if m is None:
        raise CalibrationError(f"{path}: {key} is not a numeric matrix")
    return m


def _num_node(node, key: str, other, path: Path, default):
    """The number under ``key`` in ``node`` (else in ``other``, else ``default``); text is an error."""
    n = node.getNode(key)
    if n.empty():
        n = other.getNode(key)
    if n.empty():
        return default
    if not (n.isInt() or n.isReal()):
        raise CalibrationError(f"{path}: {key} must be a number")
    v = n.real()
    if not np.isfinite(v):
        raise CalibrationError(f"{path}: {key} is not finite")
    return int(v) if v == int(v) else v


def _from_ros_yaml(path: Path, text: str) -> CameraModel:
    import yaml

    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{path}: invalid YAML ({exc.__class__.__name__})") from None
    if not isinstance(d, dict):
        raise CalibrationError(f"{path}: expected a camera_info YAML mapping")
    try:
        K = d["camera_matrix"]["data"]
        dist = d.get("distortion_coefficients") or {}
        D = dist.get("data", []) if isinstance(dist, dict) else dist
        model = str(d.get("distortion_model", "plumb_bob"))
        width, height = d["image_width"], d["image_height"]
    except (KeyError, TypeError) as exc:
        raise CalibrationError(f"{path}: camera_info YAML lacks {exc}") from None
    return from_camera_info(_image_size(width, "image_width"), _image_size(height, "image_height"),
                            _numbers(K, "camera_matrix.data", (9,)), _numbers(D, "distortion_coefficients.data"),
                            model, str(d.get("camera_name", path.stem)))


def from_camera_info(width: int, height: int, K, D, distortion_model: str = "plumb_bob",
                     name: str = "camera") -> CameraModel:
    """Build a camera from ``sensor_msgs/CameraInfo`` fields (k, d, distortion_model)."""
    dm = str(distortion_model).lower()
    model = "fisheye" if dm in ("equidistant", "fisheye", "kannala_brandt") else "pinhole"
    D = _numbers(D, "distortion coefficients (d)")
    if model == "pinhole" and D.size not in (0, 4, 5, 8, 12, 14):
        D = np.pad(D, (0, 5 - D.size))[:5] if D.size < 5 else D[:8]
    return CameraModel(width, height, _numbers(K, "camera matrix (k)", (9,)), D, model, name)


def write_opencv_xml(cam: CameraModel, path: str | Path, node_name: str = "DVXplorerM_DXU00051") -> None:
    """Write a calibration in the real camera's FileStorage XML layout."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct(node_name, cv2.FILE_NODE_MAP)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", cam.D.reshape(-1, 1))
    fs.write("image_width", cam.width)
    fs.write("image_height", cam.height)
    fs.endWriteStruct()
    fs.write("use_fisheye_model", 1 if cam.model == "fisheye" else 0)
    fs.release()


_RAY_CACHE: dict = {}


def camera_rays(cam) -> np.ndarray:
    """Per-pixel ray directions (H*W, 3) in the camera frame, scaled so that z = 1 (row-major)."""
    key = (id(cam), cam.width, cam.height, tuple(cam.K.ravel()), tuple(cam.D.ravel()), cam.model)
    hit = _RAY_CACHE.get(key)
    if hit is not None:
        return hit
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    if not cam.is_distorted:
        xn = (uv[:, 0] - cam.cx - cam.K[0, 1] * (uv[:, 1] - cam.cy) / cam.fy) / cam.fx
        yn = (uv[:, 1] - cam.cy) / cam.fy
    else:
        import cv2

        if cam.model == "fisheye":
            n = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.D.reshape(4, 1))
        else:
            n = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.D)
        xn, yn = n.reshape(-1, 2).T
    rays = np.stack([xn, yn, np.ones_like(xn)], axis=1)
    rays.setflags(write=False)
    if len(_RAY_CACHE) > 16:
        _RAY_CACHE.clear()
    _RAY_CACHE[key] = rays
    return rays
