"""Observers that write a run's outputs: the estimated trajectory (TUM) and the centroids per window (CSV)."""

from __future__ import annotations

import math

import numpy as np

from ..observe import Observer


class TumCsvExporter(Observer):
    """The TUM trajectory of the valid poses (written at ``close``) and one centroid CSV row per window.

    CSV columns: ``t_s, u0, v0, u1, v1, ...`` for ``n`` rotors, the ordered centroids when all ``n`` are
    there, else the raw ones; ``nan`` where missing.
    """

    def __init__(self, tum_path: str | None, csv_path: str | None, n: int) -> None:
        self.tum_path = tum_path
        self.csv = open(csv_path, "w") if csv_path else None  # noqa: SIM115 - closed in close()
        self.n = n
        self.t_us: list[int] = []
        self.T: list = []
        if self.csv is not None:
            cols = ["t_s"] + [f"{a}{i}" for i in range(n) for a in ("u", "v")]
            self.csv.write(",".join(cols) + "\n")

    def on_window(self, frame) -> None:
        r = frame.result
        if self.csv is not None:
            c = r.ordered_centroids if r.ordered_centroids.shape[0] == self.n else r.raw_centroids
            vals = [f"{r.t1_us * 1e-6:.6f}"]
            for i in range(self.n):
                for j in range(2):
                    v = float(c[i, j]) if i < c.shape[0] else math.nan
                    vals.append("nan" if not math.isfinite(v) else f"{v:.3f}")
            self.csv.write(",".join(vals) + "\n")
        if self.tum_path and r.pose_valid and r.T_cam_body is not None:
            self.t_us.append(r.t1_us)
            self.T.append(r.T_cam_body)

    def close(self) -> None:
        if self.csv is not None:
            self.csv.close()
            self.csv = None
        if self.tum_path:
            write_tum_file(self.tum_path, self.t_us, self.T)


def write_tum_file(path, t_us, T) -> None:
    """The estimated ``T_cam_body`` trajectory as a TUM file."""
    from ..io.tum import write_tum

    T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
    t = np.asarray(t_us, dtype=np.int64)
    write_tum(path, t, T, comment="evperiscope run: estimated T_cam_body (t x y z qx qy qz qw)")


__all__ = ["TumCsvExporter", "write_tum_file"]
