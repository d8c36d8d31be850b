"""The event scatters of :class:`~evperiscope.perception.fastdecay.FastDecay` and the LLVM intrinsics
they use (prefetch hints, the cycle counter).

Two scatters add a window's events to the time-scaled float32 accumulator: :func:`_scatter` per event,
:func:`_scatter_raw` per raw pixel after summing each pixel's time weights (dense windows). Both list
the pixels touched for the first time in the window, with their values before it.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

def _llvm_prefetch(rw: int, locality: int, doc: str):
    """A numba intrinsic ``f(arr, idx)`` issuing ``llvm.prefetch`` of ``arr[idx]`` (1-d arrays) with the given
    intent (0 read, 1 write) and temporal locality (0 none .. 3 high): a hint, no effect on results."""

    def prefetch(typingctx, arr, idx):
        sig = types.void(arr, idx)

        def codegen(context, builder, signature, args):
            from llvmlite import ir

            aryty = signature.args[0]
            ary = context.make_array(aryty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
            i8p = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
            builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, rw), ir.Constant(i32, locality),
                              ir.Constant(i32, 1)])  # 1: data cache
            return context.get_dummy_value()
        return sig, codegen

    prefetch.__doc__ = doc
    return intrinsic(prefetch)


@intrinsic
def _cycles(typingctx):
    """The CPU's cycle counter (``llvm.readcyclecounter``: the TSC on x86), for the kernel's section timings."""
    sig = types.int64()

    def codegen(context, builder, signature, args):
        from llvmlite import ir

        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(64), []),
                                            "llvm.readcyclecounter")
        return builder.call(fn, [])
    return sig, codegen



_prefetch = _llvm_prefetch(1, 3, "prefetch ``arr[idx]`` for writing, high temporal locality (the state)")
_prefetch_stream = _llvm_prefetch(0, 0, "prefetch ``arr[idx]`` for reading, no temporal locality (the window's "
                                        "events, read once)")



PREFETCH_EVENTS = 192
"""Events ahead that the scatters prefetch (one line per 4 events, non-temporal)."""

PREFETCH_RECORD = 64
PREFETCH_ACC = 24
"""Events (raw pixels) ahead whose raw-pixel record / accumulator are prefetched in the scatters. The
isolated pixels (sensor noise, sparse rims) miss the caches; the out-of-order window alone overlaps too
few of them; a miss costs several events' work.)"""


@njit(cache=True, nogil=True, inline="never")
def _scatter(acc, cand, old, ev, evb, t0, lut, base, lki, lkw, use_tab, width, height):
    """Add one window's event weights; lists the pixels touched for the first time in this window
    (``cand[:nc]``) with their values before it (``old[:nc]``). Returns ``nc``.

    A touched pixel's accumulator holds minus its value until the window ends (see the module docstring).

    Branch-free bookkeeping: every event writes its pixel and old value into the next free slot
    of ``cand`` / ``old`` and the slot is kept only on the first touch (``cand`` has one spare slot).
    ``lki[r, 0]`` / ``lkw[r, 1]`` are the rectified index and weight of raw pixel ``r`` (one record).
    """
    nl = lut.shape[0]
    nc = 0
    n = ev.shape[0]
    npx = width * height
    lkf = lki.reshape(-1)
    isz = ev.itemsize
    nb = evb.shape[0]
    for i in range(n):
        if i & 3 == 0:  # the window's events: main memory when a reader thread handed them over
            o = (i + PREFETCH_EVENTS) * isz
            if o < nb:
                _prefetch_stream(evb, o)
        if use_tab:  # prefetch the record, then (once it has arrived) the accumulator, of events ahead
            i1 = i + PREFETCH_RECORD
            if i1 < n:
                r1 = np.int64(ev[i1].y) * width + np.int64(ev[i1].x)
                if r1 < npx:
                    _prefetch(lkf, 2 * r1)
            i2 = i + PREFETCH_ACC
            if i2 < n:
                r2 = np.int64(ev[i2].y) * width + np.int64(ev[i2].x)
                if r2 < npx:
                    j2 = lki[r2, 0]
                    if j2 >= 0:
                        _prefetch(acc, j2)
        xi = np.int64(ev[i].x)
        yi = np.int64(ev[i].y)
        if xi >= width or yi >= height:
            continue
        r = yi * width + xi
        if use_tab:
            j = np.int64(lki[r, 0])
            if j < 0:
                continue
            wgt = np.float64(lkw[r, 1])
        else:
            j = r
            wgt = 1.0
        d = ev[i].t - t0
        d = min(max(d, 0), nl - 1)
        a = acc[j]
        cand[nc] = j
        old[nc] = a
        nc += np.int64(a >= 0.0)
        acc[j] = -(abs(a) + np.float32(base * lut[d] * wgt))
    return nc


# a second compiled scatter, not a flag on _scatter: it groups events per raw pixel, a different loop
@njit(cache=True, nogil=True, inline="never")
def _scatter_raw(acc, cand, old, rrf, rri, rrw, rlist, ev, evb, t0, lut, base, width, height, prefetch):
    """:func:`_scatter` for dense windows (many events per pixel).

    Per event only the time weight ``lut[t - t0]`` is summed, in float64, on the event's *raw* pixel
    (``rrf[r, 1]``, zero between windows; ``rlist`` lists the raw pixels hit). The undistortion (rectified
    pixel ``rri[r, 0]``, area weight ``rrw[r, 1]``) and the float32 accumulator are then visited once per
    raw pixel hit, not per event: at high rates a pixel gets tens of events per window. The three are
    views of one 16-byte record per raw pixel (see :class:`FastDecay`), so an isolated pixel costs one
    cache line there, not two. Without an undistortion table the record is the identity with weight 1.
    """
    nl = lut.shape[0]
    nr = 0
    n = ev.shape[0]
    npx = width * height
    rff = rrf.reshape(-1)
    isz = ev.itemsize
    nb = evb.shape[0]
    for i in range(n):
        if i & 3 == 0:
            o = (i + PREFETCH_EVENTS) * isz
            if o < nb:
                _prefetch_stream(evb, o)
        i1 = i + PREFETCH_RECORD
        if prefetch and i1 < n:
            r1 = np.int64(ev[i1].y) * width + np.int64(ev[i1].x)
            if r1 < npx:
                _prefetch(rff, 2 * r1 + 1)
        xi = np.int64(ev[i].x)
        yi = np.int64(ev[i].y)
        if xi >= width or yi >= height:
            continue
        r = yi * width + xi
        d = ev[i].t - t0
        d = min(max(d, 0), nl - 1)
        a = rrf[r, 1]
        rlist[nr] = r
        nr += np.int64(a == 0.0)
        rrf[r, 1] = a + lut[d]
    nc = 0
    for q in range(nr):
        q2 = q + PREFETCH_ACC
        if q2 < nr:
            j2 = rri[rlist[q2], 0]
            if j2 >= 0:
                _prefetch(acc, j2)
        r = rlist[q]
        tw = rrf[r, 1]
        rrf[r, 1] = 0.0
        j = np.int64(rri[r, 0])
        if j < 0:
            continue
        wgt = np.float64(rrw[r, 1])
        a = acc[j]
        cand[nc] = j
        old[nc] = a
        nc += np.int64(a >= 0.0)
        acc[j] = -(abs(a) + np.float32(base * tw * wgt))
    return nc
