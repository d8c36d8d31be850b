"""The images and 2D overlays of a recording: built, encoded and logged beside the run loop.

The decay JPEG, the mask PNG, the blue centroids, green reprojections and red yaw arrow of a window
become rows under the pinhole ``paths.IMAGE``, sent with ``rr.send_columns`` every ``flush_every``
images (within 0.1 s when streaming, at once when idle).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import numpy as np
import rerun as rr

from .. import paths as P
from ..imaging import DecayJpeg, encode_mask
from .columns import Columns
from .shapes import yaw_arrow

IMAGE_PATHS = (P.DECAY, P.MASK, P.CENTROIDS, P.REPROJECTED, P.YAW_ARROW)


class ImageWorker:
    """The image rows of a :class:`RerunObserver` ``obs`` (its ``rec``, ``camera``, ``geometry``,
    ``flush_every``, ``grpc_url`` and timeline kind are read when a row is built or sent).

    With ``thread`` the encoding and logging run on a worker thread (OpenCV and the Rerun SDK release
    the GIL, so this overlaps the pipeline); its bounded queue makes the run loop wait rather than
    drop images. Without it, :meth:`submit` encodes and sends at once.
    """

    def __init__(self, obs: Any, jpeg_quality: int, colormap: bool, thread: bool) -> None:
        self.obs = obs
        self._jpeg = DecayJpeg(jpeg_quality, colormap=colormap)
        self._cols = {p: Columns() for p in IMAGE_PATHS}
        self.pending = 0
        self._sent_wall = time.monotonic()
        self._send_lock = threading.Lock()
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if thread:
            self._queue = queue.Queue(maxsize=4)
            self._thread = threading.Thread(target=self._run, daemon=True, name="rerun-images")
            self._thread.start()

    def submit(self, t_us: int, wi: int, r: Any, src: Any, mask: np.ndarray | None) -> None:
        """One window's images (materialised by the caller) and overlays, to the worker or logged now."""
        if self._queue is not None:
            self._queue.put((t_us, wi, r, src, mask))  # waits while the worker is 4 windows behind
            return
        self.add(t_us, wi, r, src, mask)
        if self.pending >= self.obs.flush_every or self.obs.grpc_url is not None:
            self.send()

    def _run(self) -> None:
        q = self._queue
        while True:
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:  # idle (paused, stepping, a slow source): show what is pending
                if self.pending:
                    self.send()
                continue
            try:
                if item is None:
                    self.send()
                    return
                if item == "send":
                    self.send()
                    continue
                t_us, wi, r, src, mask = item
                self.add(t_us, wi, r, src, mask)
                if self.pending >= self.obs.flush_every or (
                        self.obs.grpc_url is not None and time.monotonic() - self._sent_wall > 0.1):
                    self.send()
            except Exception as exc:  # noqa: BLE001 - never kill the run loop from the viewer side
                import warnings

                warnings.warn(f"rerun image logging failed: {exc}", RuntimeWarning, stacklevel=1)
            finally:
                q.task_done()

    def flush(self) -> None:
        """Every submitted image encoded and sent."""
        if self._thread is not None:
            self._queue.put("send")
            self._queue.join()
        else:
            self.send()

    def stop(self) -> None:
        """End the worker thread (after it has sent what it holds)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def add(self, t_us: int, wi: int, r: Any, src: Any, mask: np.ndarray | None) -> None:
        """Encode one window's images and 2D overlays into the pending rows (sent by :meth:`send`)."""
        cols = self._cols
        blob = self._jpeg.encode(src)
        if blob is not None:
            cols[P.DECAY].add(t_us, wi, b=blob, m="image/jpeg")
        if mask is not None:
            cols[P.MASK].add(t_us, wi, b=encode_mask(mask), m="image/png")
        raw = getattr(r, "raw_centroids", None)
        raw = np.zeros((0, 2)) if raw is None else np.asarray(raw, dtype=float).reshape(-1, 2)
        cols[P.CENTROIDS].add(t_us, wi, p=raw[np.all(np.isfinite(raw), axis=1)])
        rp = getattr(r, "reprojected", None)
        if rp is not None:
            rp = np.asarray(rp, dtype=float).reshape(-1, 2)
            ok = np.all(np.isfinite(rp), axis=1)
            labels = [P.ROTOR_LABELS4[i] if len(rp) == 4 else str(i) for i in np.flatnonzero(ok)]
            cols[P.REPROJECTED].add(t_us, wi, p=rp[ok], lab=labels)
        else:
            cols[P.REPROJECTED].add(t_us, wi, p=np.zeros((0, 2)), lab=[])
        obs = self.obs
        arrow = yaw_arrow(r, obs.camera, obs.geometry) if obs.camera is not None else None
        if arrow is not None:
            cols[P.YAW_ARROW].add(t_us, wi, o=np.asarray(arrow[0], float).reshape(1, 2),
                                  v=np.asarray(arrow[1], float).reshape(1, 2))
        else:
            cols[P.YAW_ARROW].add(t_us, wi, o=np.zeros((0, 2)), v=np.zeros((0, 2)))
        self.pending += 1

    def send(self) -> None:
        """Send the pending images and overlays, one ``send_columns`` per entity (any thread, one at a time)."""
        with self._send_lock:
            for path, c in self._cols.items():
                if not len(c):
                    continue
                rows = c.rows
                if "b" in rows:
                    cols = rr.EncodedImage.columns(blob=rows["b"], media_type=rows["m"])
                elif "v" in rows:
                    lens = [len(o) for o in rows["o"]]
                    cols = rr.Arrows2D.columns(origins=np.concatenate(rows["o"]),
                                               vectors=np.concatenate(rows["v"])).partition(lens)
                else:
                    lens = [len(p) for p in rows["p"]]
                    kw = {"labels": [lab for row in rows["lab"] for lab in row]} if "lab" in rows else {}
                    cols = rr.Points2D.columns(positions=np.concatenate(rows["p"]), **kw).partition(lens)
                self.obs.rec.send_columns(path, indexes=c.indexes(bool(self.obs._as_timestamp)), columns=cols)
                c.clear()
            self.pending = 0
            self._sent_wall = time.monotonic()
