"""``evperiscope bench pipeline``: per-stage timings at 0.2-100 Mev/s, beside the paper's straightforward baseline.

The event streams are synthetic and seeded (:class:`~evperiscope.sim.synthetic.PropellerEvents`: blade
points of four spinning two-blade propellers projected through the real
DVXplorer fisheye, plus uniform background noise), so the benchmark needs no
file. numba kernels are compiled (cached) and warmed up before timing.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from ..camera import CameraModel, default_camera
from ..events import EVENT_DTYPE, Window
from ..observe import Observer
from ..perception.fastdecay import SECTIONS, cycles_per_second
from ..sim.synthetic import hover_windows


# ---------------------------------------------------------------- the paper, straightforwardly

class BaselinePipeline:
    """The paper implemented the obvious way, for the speed-up ratio (same stages, same outputs).

    Full-image float decay multiplied every window, events undistorted through the
    table and added with ``np.add.at``, numpy mean/std over the non-zero pixels,
    OpenCV opening/dilation on the full image, ``np.nonzero``, ``cv2.kmeans`` with
    k-means++ seeding, iterative PnP for the first pose, filterpy's EKF with a
    numeric Jacobian.
    """

    def __init__(self, config=None, camera: CameraModel | None = None) -> None:
        import cv2  # noqa: F401

        from ..config import Config
        from ..estimation.ekf import PoseEKF

        self.cfg = config if config is not None else Config()
        self.cam = camera if camera is not None else default_camera()
        self.S = np.zeros((self.cam.height, self.cam.width), dtype=np.float64)
        from ..perception.decay import undistort_lookup

        self.u_r, self.v_r, self.w_r = undistort_lookup(self.cam)  # same event weights as ours
        self.B = self.cfg.geometry.rotor_positions_body
        self.K = self.cam.K_rect
        e = self.cfg.estimation
        self.ekf = PoseEKF(self.B, self.K, e.q_pose, e.q_vel, e.r_px2, e.p0_pose, e.p0_vel, compiled=False,
                           numeric=True)
        self.stable = 0

    def step(self, win: Window) -> dict[str, float]:
        import cv2

        from ..estimation.ekf import state_from_T
        from ..estimation.ordering import order_by_geometry
        from ..estimation.pnp import iterative_pose

        pc = self.cfg.perception
        tau_us = pc.tau_ms * 1000.0
        clock = time.perf_counter
        t0 = clock()
        c0 = time.thread_time()
        self.S *= np.exp(-(win.t1_us - win.t0_us) / tau_us)
        ev = win.events
        if ev.shape[0]:
            x = ev["x"].astype(np.intp)
            y = ev["y"].astype(np.intp)
            u = self.u_r[y, x]
            v = self.v_r[y, x]
            ok = u >= 0
            wgt = self.w_r[y[ok], x[ok]] * np.exp(-(win.t1_us - ev["t"][ok]) / tau_us)
            np.add.at(self.S, (v[ok], u[ok]), wgt)
        t1 = clock()
        c1 = time.thread_time()
        nz = self.S[self.S > pc.nonzero_floor]
        thr = min(nz.mean() + pc.threshold_k * nz.std(), 0.35 * nz.max()) if nz.size else np.inf
        mask = (self.S > thr).astype(np.uint8) * 255
        k3 = np.ones((3, 3), np.uint8)
        mask = cv2.dilate(cv2.morphologyEx(mask, cv2.MORPH_OPEN, k3), k3)
        vv, uu = np.nonzero(mask)
        pts = np.column_stack([uu, vv]).astype(np.float32)
        t2 = clock()
        cent = None
        if pts.shape[0] >= 4:
            crit = (cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, pc.kmeans_max_iter, 0.01)
            _, _, cent = cv2.kmeans(pts, 4, None, crit, 1, cv2.KMEANS_PP_CENTERS)
        t3 = clock()
        ordered = None
        if cent is not None:
            perm, _ = order_by_geometry(cent.astype(np.float64), self.B[:, :2])
            ordered = cent[perm].astype(np.float64)
        t4 = clock()
        if ordered is not None:
            if not self.ekf.initialized:
                T = iterative_pose(ordered, self.B, self.K)
                if T is not None and 0 < T[2, 3] < 20:
                    self.ekf.initialize(state_from_T(T), win.t1_us)
            else:
                self.ekf.predict(win.t1_us)
                self.ekf.update(ordered, np.arange(4))
        t5 = clock()
        return {"decay": (t1 - t0) * 1e3, "segment": (t2 - t1) * 1e3, "cluster": (t3 - t2) * 1e3,
                "order": (t4 - t3) * 1e3, "estimate": (t5 - t4) * 1e3, "total": (t5 - t0) * 1e3,
                "decay cpu": (c1 - c0) * 1e3}


# ---------------------------------------------------------------- benchmark

@njit(cache=True, nogil=True)
def _read_events(ev):
    """Touch every event's x, y and t once (the work any implementation of the decay must do)."""
    s = 0
    for i in range(ev.shape[0]):
        s += np.int64(ev[i].x) + np.int64(ev[i].y) + ev[i].t
    return s


@njit(cache=True, nogil=True)
def _chase(nxt, n):
    j = 0
    for _ in range(n):
        j = nxt[j]
    return j


@njit(cache=True, nogil=True)
def _gather(arr, idx):
    s = 0
    for i in range(idx.shape[0]):
        s += arr[idx[i]]
    return s


def random_read_ns(mb: int = 16, n: int = 200_000, seed: int = 0) -> tuple[float, float]:
    """``(dependent, independent)`` ns per random cache-line read over an ``mb`` MB array: a pointer chase
    (each address comes from the previous read, as a miss the core cannot overlap) and a gather of the
    same number of random lines (addresses known ahead: the misses overlap). What a scattered access to
    the decay state costs on this machine, when it misses the caches."""
    rng = np.random.default_rng(seed)
    lines = (mb << 20) // 64
    a = np.zeros(lines * 8, dtype=np.int64)
    perm = rng.permutation(lines) * 8  # one element per 64-byte line, visited in a random cycle
    a[perm] = np.roll(perm, -1)
    _chase(a, 1000)
    t0 = time.perf_counter()
    _chase(a, n)
    dep = (time.perf_counter() - t0) / n * 1e9
    idx = rng.integers(0, lines, n) * 8
    _gather(a, idx[:1000])
    t0 = time.perf_counter()
    _gather(a, idx)
    ind = (time.perf_counter() - t0) / n * 1e9
    return dep, ind


def read_floor_ms(windows) -> list[float]:
    """Wall time (ms) of one compiled pass reading each window's events (x, y, t), window by window, from
    wherever they sit: the memory floor of the decay stage, measured on the same stored windows."""
    _read_events(np.zeros(1, dtype=EVENT_DTYPE))  # compiled (or loaded from the cache) before timing
    out = []
    clock = time.perf_counter
    for w in windows:
        t0 = clock()
        _read_events(w.events)
        out.append((clock() - t0) * 1e3)
    return out


STAGES = ("decay", "segment", "cluster", "order", "estimate", "total", "decay cpu", "cpu")
"""Stage wall-clock times, then CPU times (``time.thread_time``) of the decay stage and of the whole
window, which a loaded shared machine inflates much less than wall time."""
WALL = STAGES[:6]


class _CpuTimed:
    """Wraps the pipeline's decay state: records the thread CPU time of each ``window`` call (and reads
    the kernel's own section timings)."""

    def __init__(self, state) -> None:
        self.state = state
        self.last_ms = 0.0
        self._window = state.window

    def __call__(self, *a, **kw):
        c0 = time.thread_time()
        out = self._window(*a, **kw)
        self.last_ms = (time.thread_time() - c0) * 1e3
        return out

    def sections(self) -> np.ndarray:
        """The compiled kernel's section cycle counts of the last window (:data:`fastdecay.SECTIONS`)."""
        return self.state.section_cycles.copy()


NOISE_FRACTION = 0.05
NOISE_CAP_EV_S = 5e5
"""Background noise of the synthetic streams: 5 % of the rate, at most 0.5 Mev/s (a sensor's own noise
does not grow with the propellers' event rate)."""


def _windows(rate_mev: float, n: int, altitude: float):
    noise = min(NOISE_FRACTION, NOISE_CAP_EV_S / (rate_mev * 1e6))
    return hover_windows(n, z_m=altitude, rate_ev_s=rate_mev * 1e6, seed=7, noise_frac=noise)


BLOCK = 10
"""Stored windows are stepped in blocks of this many, ours then the baseline."""


class _OursTimes(Observer):
    """Our pipeline's stage times per window after the ``warm`` first ones (wall, the decay's and the
    step's thread CPU time, the decay kernel's sections), valid poses and events."""

    def __init__(self, timed: _CpuTimed, warm: int) -> None:
        self.timed = timed
        self.warm = warm
        self.ours: dict[str, list[float]] = {k: [] for k in STAGES}
        self.sections: list[np.ndarray] = []
        self.valid = 0
        self.n_ev = 0

    def on_window(self, frame) -> None:
        w, r = frame.window, frame.result
        if w.index < self.warm:
            return
        self.valid += int(r.pose_valid)
        self.n_ev += len(w)
        for k in WALL:
            self.ours[k].append(r.timings_ms[k])
        self.ours["decay cpu"].append(self.timed.last_ms)
        self.ours["cpu"].append(frame.step_cpu_s * 1e3)
        self.sections.append(self.timed.sections())


def _time_rate(rate_mev: float, n_timed: int, altitude: float, baseline: bool, warm: int = 40,
               inline: bool = False):
    """Ours and the baseline on the same seeded stream.

    Default: the timed windows are generated first (as a reader thread would hand them over) and both
    implementations then step through them in blocks of ``BLOCK`` windows, each after its own warm-up on
    the same warm-up windows.
    ``inline``: each window is generated just before each implementation steps it (ours over the whole
    stream, then the baseline over the regenerated stream).
    """
    from ..pipeline import Pipeline
    from ..runtime import RunLoop, WindowSource

    pl = Pipeline()
    timed = _CpuTimed(pl.decay_state)
    pl.decay_state.window = timed  # instance attribute: only this pipeline's decay calls are timed
    acc = _OursTimes(timed, warm)
    loop = RunLoop(pl, [acc])
    theirs: dict[str, list[float]] = {k: [] for k in STAGES}
    floor: list[float] = []
    base = BaselinePipeline() if baseline else None

    def step_base(w):
        c0 = time.thread_time()
        tb = base.step(w)
        c1 = time.thread_time()
        if w.index >= warm:
            for k in WALL:
                theirs[k].append(tb[k])
            theirs["decay cpu"].append(tb["decay cpu"])
            theirs["cpu"].append((c1 - c0) * 1e3)

    if inline:
        loop.run(WindowSource(w for w, _T in _windows(rate_mev, warm + n_timed, altitude)))
        if base is not None:
            for w, _T in _windows(rate_mev, warm + n_timed, altitude):
                step_base(w)
    else:
        stored = []
        for w, _T in _windows(rate_mev, warm + n_timed, altitude):
            if w.index < warm:
                loop.run(WindowSource([w]))
                if base is not None:
                    step_base(w)
            else:
                stored.append(w)
        for b0 in range(0, len(stored), BLOCK):
            # blocks of consecutive windows, each implementation in turn (both see the same load drift;
            # within a block each keeps its own state in cache, as when it runs alone)
            loop.run(WindowSource(stored[b0:b0 + BLOCK]))
            if base is not None:
                for w in stored[b0:b0 + BLOCK]:
                    step_base(w)
        # the memory floor last, over the same windows in the same order (by then back in main memory)
        floor = read_floor_ms(stored)
    ours, valid, n_ev, sections = acc.ours, acc.valid, acc.n_ev, acc.sections
    return ours, theirs, valid, n_ev / max(n_timed, 1), floor, np.array(sections).reshape(-1, len(SECTIONS))


def _rate_rows(rate: float, n: int, args, hz: float, targets: dict, tables) -> dict:
    """Time one rate (``n`` windows) and add its rows to the stage, per-event, section and ratio tables."""
    tab, per_ev, sec, ratio = tables
    ours, theirs, valid, ev_per_win, floor, cyc = _time_rate(rate, n, args.altitude, not args.no_baseline,
                                                                inline=args.inline)

    def fmt(d):
        return [f"{np.median(d[k]):.3f} / {np.percentile(d[k], 95):.3f}" for k in STAGES]

    tab.add(f"{rate:g}", "ours", *fmt(ours), round(100.0 * valid / n, 1))
    dc = float(np.median(ours["decay cpu"]))
    per_ev.add(f"{rate:g}", int(round(ev_per_win)), round(dc, 4), round(dc * 1e6 / max(ev_per_win, 1), 1),
               round(float(np.median(np.subtract(ours["cpu"], ours["decay cpu"]))), 4))
    sec_ms = np.median(cyc, axis=0) / hz * 1e3 if cyc.shape[0] else np.full(len(SECTIONS), np.nan)
    sec.add(f"{rate:g}", *[round(float(v), 4) for v in sec_ms], round(float(np.median(floor)), 4) if floor else "-")
    entry = {"ours": {k: {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95))}
                      for k, v in ours.items()}, "windows": n, "events_per_window": ev_per_win,
             "read_events_ms": float(np.median(floor)) if floor else None,
             "decay_sections_ms": {k: float(v) for k, v in zip(SECTIONS, sec_ms)}}
    mo = float(np.median(ours["total"]))
    co = float(np.median(ours["cpu"]))
    mb = cb = math.nan
    if theirs["total"]:
        tab.add(f"{rate:g}", "baseline", *fmt(theirs), "")
        entry["baseline"] = {k: {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95))}
                             for k, v in theirs.items()}
        mb = float(np.median(theirs["total"]))
        cb = float(np.median(theirs["cpu"]))
    tgt = targets.get(float(rate))
    meets = meets_cpu = tstr = ""
    if tgt is not None:
        pick = (lambda v: float(np.median(v))) if tgt[0] == "median" else (lambda v: float(np.percentile(v, 95)))
        meets = "yes" if pick(ours["total"]) <= tgt[1] else "NO"
        meets_cpu = "yes" if pick(ours["cpu"]) <= tgt[1] else "NO"
        tstr = f"{tgt[0]} <= {tgt[1]:g}"
    r = mb / mo if mo > 0 and math.isfinite(mb) else math.nan
    rc = cb / co if co > 0 and math.isfinite(cb) else math.nan

    def num(v, d):
        return round(v, d) if math.isfinite(v) else "-"

    ratio.add(f"{rate:g}", num(mo, 4), num(mb, 3), num(r, 1), num(co, 4), num(cb, 3), num(rc, 1), tstr, meets,
              meets_cpu)
    entry["cpu_ratio"] = rc
    entry["ratio"] = r
    return entry


def run(args):
    from ..report import Report

    # compile (or load the numba cache) and warm up before anything is timed
    _time_rate(1.0, 5, args.altitude, False, warm=10)
    read_floor_ms([])
    hz = cycles_per_second()
    rep = Report("evperiscope bench pipeline: per-window stages, synthetic propellers (seeded), one core")
    tab = rep.table("median / p95 per stage (ms)", ["Mev/s", "impl", *STAGES, "valid %"])
    per_ev = rep.table("decay stage per event (CPU, median window)", ["Mev/s", "events/window", "decay cpu ms",
                                                                      "ns/event", "rest of window cpu ms"])
    sec = rep.table("inside the decay kernel: median ms per window by section, and the memory floor",
                    ["Mev/s", *SECTIONS, "read events"])
    dep, ind = random_read_ns()
    mem = rep.table("this machine: a random cache-line read over 16 MB (the decay state is 17 MB)",
                    ["dependent ns (pointer chase)", "independent ns (gather)"])
    mem.add(round(dep, 1), round(ind, 1))
    ratio = rep.table("speed-up over the straightforward baseline (median per window, same run)",
                      ["Mev/s", "ours ms", "baseline ms", "ratio", "ours cpu ms", "baseline cpu ms", "cpu ratio",
                       "target ms", "meets (wall)", "meets (cpu)"])
    targets = {1.0: ("median", 0.4), 20.0: ("median", 0.6), 100.0: ("p95", 5.0)}
    data = {"random_read_ns": {"dependent": dep, "independent": ind}}
    for rate in args.rates:
        n = max(20, args.windows // 3) if rate >= 50 else args.windows
        data[f"{rate:g}"] = _rate_rows(rate, n, args, hz, targets, (tab, per_ev, sec, ratio))
    rep.data = data
    inline = args.inline
    rep.notes.append("synthetic hover at %.1f m: 4 two-blade propellers (own speeds) plus uniform noise "
                     "(5 %% of the rate, at most 0.5 Mev/s), raw fisheye pixels; the first 40 windows are "
                     "warm-up; %s" % (args.altitude, (
                         "--inline: each window generated just before it is timed (ours over the whole stream, "
                         "then the baseline over the same seeded stream)") if inline else (
                         "the timed windows are generated first, then ours and the baseline step through the "
                         "same windows in turns of %d consecutive windows (as windows handed over by a reader "
                         "thread; --inline generates each window just before it is timed)" % BLOCK)))
    rep.notes.append("decay kernel sections: cycle counter (%.2f GHz here) read inside the compiled kernel each "
                     "window; events pass = the scatter over the window's events, births = running sums and new "
                     "live pixels, deaths = this window's death bucket and bucket pushes, threshold = candidates, threshold and mask "
                     "box; read events = one compiled pass touching each stored window's x, y, t (13-byte events), "
                     "timed after ours and the baseline over the same windows: the memory floor of any decay stage "
                     "on this machine (not measured with --inline)" % (hz / 1e9))
    rep.notes.append("ratio target >= 10x; timings are wall clock on a shared machine: a loaded machine "
                     "inflates every number (run it alone for the real figure)")
    return rep
