"""The Rerun SDK's own cost per logged row: ``rr.log`` per row vs one ``rr.send_columns`` batch (bench viz)."""

from __future__ import annotations

import time

import numpy as np
import rerun as rr

from ..viz.rerun_bridge.columns import time_index


def measure_series_logging(n: int = 2000) -> dict[str, float]:
    """Microseconds per scalar row: ``rr.log`` per row vs one ``rr.send_columns`` batch (bench viz)."""
    rec = rr.RecordingStream("evperiscope-bench")
    rec.memory_recording()
    t_us = 1_700_000_000_000_000 + np.arange(n, dtype=np.int64) * 5000
    vals = np.random.default_rng(0).random((n, 3))
    t0 = time.perf_counter()
    for i in range(n):
        rec.set_time("t", timestamp=np.datetime64(int(t_us[i]), "us"))
        rec.set_time("window", sequence=i)
        rec.log("series/a", rr.Scalars(vals[i]))
    t1 = time.perf_counter()
    rec.send_columns("series/b", indexes=[time_index(t_us, True), rr.TimeColumn("window", sequence=np.arange(n))],
                     columns=rr.Scalars.columns(scalars=vals))
    t2 = time.perf_counter()
    rec.flush()
    return {"log_us": (t1 - t0) / n * 1e6, "columns_us": (t2 - t1) / n * 1e6}


def measure_image_logging(n: int = 300) -> dict[str, float]:
    """Microseconds per row of a 16 kB JPEG and of a 4-point Points2D: ``rr.log`` vs one ``rr.send_columns``."""
    rec = rr.RecordingStream("evperiscope-bench")
    rec.memory_recording()
    rng = np.random.default_rng(0)
    blob = rng.integers(0, 256, 16_000, dtype=np.uint8).tobytes()
    pts = rng.random((n, 4, 2)) * 100
    t_us = 1_700_000_000_000_000 + np.arange(n, dtype=np.int64) * 5000
    idx = [time_index(t_us, True), rr.TimeColumn("window", sequence=np.arange(n))]
    out = {}
    t0 = time.perf_counter()
    for i in range(n):
        rec.set_time("t", timestamp=np.datetime64(int(t_us[i]), "us"))
        rec.log("img/a", rr.EncodedImage(contents=blob, media_type="image/jpeg"))
    t1 = time.perf_counter()
    rec.send_columns("img/b", indexes=idx, columns=rr.EncodedImage.columns(blob=[blob] * n,
                                                                           media_type=["image/jpeg"] * n))
    t2 = time.perf_counter()
    out["image_log_us"], out["image_columns_us"] = (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6
    t0 = time.perf_counter()
    for i in range(n):
        rec.set_time("t", timestamp=np.datetime64(int(t_us[i]), "us"))
        rec.log("pts/a", rr.Points2D(pts[i], colors=[(0, 0, 255)], radii=5.0))
    t1 = time.perf_counter()
    rec.send_columns("pts/b", indexes=idx, columns=rr.Points2D.columns(positions=pts.reshape(-1, 2)).partition([4] * n))
    t2 = time.perf_counter()
    out["points_log_us"], out["points_columns_us"] = (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6
    rec.flush()
    return out
