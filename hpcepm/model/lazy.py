"""The lazy path: an exact AQS step that touches only the rows whose stability it can change
(issue 25; the measurement behind it: docs/LAZY.md; the invariant also in docs/MODEL.md, "The lazy path").

The lattice (n0, n1, n2) = (1, L, L) in 2D, (L, L, L) in 3D is cut into blocks of (b0, b1, b2) sites
((1, B, B), (B, B, B)); block q = (q0, q1, q2) holds the sites q_a b_a .. q_a b_a + b_a - 1, and each
block is cut into its b0 b1 segments of one row (b2 contiguous sites; segment r holds the flat indices
r b2 .. r b2 + b2 - 1): the bounds live on the blocks, the syncs on the segments. The events (site x_e,
increment d_e) since the last flush are kept in order, e = Ef .. E - 1. Per block b, since the last flush:

    U_b = sum_e |d_e| T_{+sign d_e}(b, x_e),   D_b = sum_e |d_e| T_{-sign d_e}(b, x_e)
    T_{+-}(b, x) = max_{j in b} max(+-G(j - x), 0)       (bound_tables: a box maximum of G+ and G-)

so that any s_j of b rises by at most U_b(E) - U_b(e) and falls by at most D_b(E) - D_b(e) over the
events e .. E - 1. Per segment r (of block b), at its last sync:

    eb_r            events synced into it: s_j (j in r) = the field after events 0 .. eb_r - 1
    umin_r          min_{j in r} (th_j - s_j),  lmin_r = min (th_j + s_j),  smax_r = max |s_j|
    bu_r, bd_r      U_b and D_b then

Invariant (exactness): for every j of segment r, at strain gamma,

    th_j - (s_j + gamma) >= umin_r - (U_b - bu_r) - slack_b - gamma
    th_j + (s_j + gamma) >= lmin_r - (D_b - bd_r) - slack_b + gamma
    slack_b = 4 u (E - Ef + 4) (smax_b + thmax + |gamma| + U_b + D_b),   u = 2^-53

where slack_b covers the rounding of the deferred sum (at most E - Ef terms), of the bounds' sums and
differences and of the comparison (smax_b: the largest smax_r of the block, thmax the largest threshold
so far). A block keeps keyU_b = min_r (umin_r + bu_r) and keyD_b = min_r (lmin_r + bd_r), so that one
test per block (keyU_b - U_b - 2 slack_b - gamma > 0 and keyD_b - D_b - 2 slack_b + gamma > 0) certifies
all its segments; only the segments of a block that fails it are tested. A step therefore finds every
unstable site by syncing (adding the pending events, then scanning) only the segments that fail their
test, and the next trigger (the smallest margin, first flat index on ties) among the segments whose lower
bound is at or below the exact minimum of the segment with the smallest lower bound.

A sync adds the pending events to each site in event order with the eager sparse path's own operation
(s_j += d_e G(j - x_e), sparse._add): without flushes the field is bitwise the eager sparse-only one. A
flush (one FFT of every pending event onto the field at the last flush, sf, then s = sf: no event is
counted twice) makes every segment exact and restarts U, D at 0; it runs every `period` events, when a
step's bound updates would cost more than it, and when the syncs since the last one have cost one (the
cost weights below are fixed, so the path's decisions, hence its bits, are a function of the state
alone, never of timing or of the thread count).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_U4 = 4.0 * 2.0 ** -53
# A sync reads one kernel row segment per pending event, at a place that follows the event, not memory
# order: it is latency bound. The read of event e + PREFETCH is started while event e is added
# (microbenchmark at 2D L = 2048, 16-site segments, events far apart: 58 ns per event without, 17 with 16).
PREFETCH = 16


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Numba: LLVM's prefetch of arr[idx] for reading (a hint: it changes no value)."""
    sig = types.void(arr, types.intp)

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3),
                          ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


class Geometry(NamedTuple):
    """The lattice (n0, n1, n2), the block sides (b0, b1, b2) and the blocks per axis (m0, m1, m2)."""

    n0: int
    n1: int
    n2: int
    b0: int
    b1: int
    b2: int
    m0: int
    m1: int
    m2: int


def geometry(dim: int, L: int, B: int) -> Geometry:
    if dim == 2:
        return Geometry(1, L, L, 1, B, B, 1, L // B, L // B)
    return Geometry(L, L, L, B, B, B, L // B, L // B, L // B)


def bound_tables(g: np.ndarray, geo: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """(TC, TW), flat float32: the midrange and the half-range of G over the window of block q seen from a
    unit event at x, TC = (max + min) / 2, TW = (max - min) / 2 of G(b dq - p + t) over t in the box, for the
    source phase p = x mod b (per axis) and the block offset dq = q - x // b (mod m), so that
    G(j - x) in [TC - TW, TC + TW] for every j of the block, 0 for the near blocks (dq in {-1, 0, 1}^D,
    bounded per segment by near_tables); contiguous in dq for each phase. Index
    ((p0 b1 + p1) b2 + p2) NB + (dq0 m1 + dq1) m2 + dq2. TW is rounded up (one ulp of TC + TW on top)
    so that the interval holds in floating point too. The window of the source's own block (dq = 0)
    leaves the source site out (G(0) = -1 would make the whole block's range 0.57 wide in 2D instead of
    0.14): a step syncs the segments of its own sites (sync_sources), so the table bounds the others."""
    n = (geo.n0, geo.n1, geo.n2)
    b = (geo.b0, geo.b1, geo.b2)
    m = (geo.m0, geo.m1, geo.m2)
    g3 = np.asarray(g, dtype=np.float64).reshape(n)
    box = []
    for sign in (1.0, -1.0):  # box max of G, then of -G (the box min); 24 bytes per site at most
        a = sign * g3
        a[0, 0, 0] = -np.inf  # the source itself is left out: a step syncs its sources' segments
        box.append(_box_max(a, b))
    hi_box, lo_box = box
    # the blocks at offsets dq in {-1, 0, 1}^D get the per-segment near tables instead (near_tables)
    near = np.ones(m, dtype=bool)
    for ax in range(3):
        sel = np.zeros(m[ax], dtype=bool)
        sel[[0, 1 % m[ax], -1]] = True
        if ax == 0 and n[0] == 1:
            sel[:] = True
        shape = [1] * 3
        shape[ax] = m[ax]
        near &= sel.reshape(shape)
    NB = m[0] * m[1] * m[2]
    tc32 = np.empty(b[0] * b[1] * b[2] * NB, dtype=np.float32)
    tw32 = np.empty_like(tc32)
    ph = 0
    for p0 in range(b[0]):  # one source phase at a time: NB entries of float64 temporaries
        for p1 in range(b[1]):
            for p2 in range(b[2]):
                ix = np.ix_(*[(b[ax] * np.arange(m[ax]) - p) % n[ax] for ax, p in enumerate((p0, p1, p2))])
                hi, lo = hi_box[ix], -lo_box[ix]
                tc = 0.5 * (hi + lo)
                tw = 0.5 * (hi - lo)
                tw = tw + np.spacing(np.abs(tc) + tw)  # the rounding of the two lines above
                tc[near] = 0.0
                tw[near] = 0.0
                # float32 (half the memory traffic of the bound updates, which read both tables for
                # every block and event): TC rounded to nearest, TW widened by that and rounded up
                c32 = tc.astype(np.float32)
                w = tw + np.abs(tc - c32.astype(np.float64))
                w32 = w.astype(np.float32)
                low = w32.astype(np.float64) < w
                w32[low] = np.nextafter(w32[low], np.float32(np.inf))
                tc32[ph * NB:(ph + 1) * NB] = c32.reshape(-1)
                tw32[ph * NB:(ph + 1) * NB] = w32.reshape(-1)
                ph += 1
    return tc32, tw32


def _box_max(a: np.ndarray, b: tuple[int, int, int]) -> np.ndarray:
    """a[o] <- max over t in [0, b) per axis of a[o + t] (periodic), in place, one copy at a time."""
    for ax in range(3):
        if b[ax] == 1:
            continue
        src = a.copy()
        L = a.shape[ax]
        for t in range(1, b[ax]):
            head = [slice(None)] * 3
            head[ax] = slice(0, L - t)
            tail = [slice(None)] * 3
            tail[ax] = slice(L - t, L)
            fwd = [slice(None)] * 3
            fwd[ax] = slice(t, L)
            wrap = [slice(None)] * 3
            wrap[ax] = slice(0, t)
            np.maximum(a[tuple(head)], src[tuple(fwd)], out=a[tuple(head)])
            np.maximum(a[tuple(tail)], src[tuple(wrap)], out=a[tuple(tail)])
        del src
    return a


def near_tables(g: np.ndarray, geo: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """(NC, NW), flat float32: the midrange and half-range of G over segment a (< b0 b1) of the block at
    offset dq in {-1, 0, 1}^3 (2D: dq0 = 0) from the source's block, for the source phase p, the source
    site itself left out: the near field bounded per segment rather than per block. Index
    ((p0 b1 + p1) b2 + p2) 27 nseg + ((dq0 + 1) 9 + (dq1 + 1) 3 + dq2 + 1) nseg + a, nseg = b0 b1."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    g3 = np.asarray(g, dtype=np.float64).reshape(n0, n1, n2)
    nseg = b0 * b1
    p0, p1, p2, d0, d1, d2, a0, a1, t = np.meshgrid(
        np.arange(b0), np.arange(b1), np.arange(b2), np.arange(-1, 2), np.arange(-1, 2), np.arange(-1, 2),
        np.arange(b0), np.arange(b1), np.arange(b2), indexing="ij", sparse=True)
    r0 = d0 * b0 + a0 - p0
    r1 = d1 * b1 + a1 - p1
    r2 = d2 * b2 + t - p2
    val = g3[r0 % n0, r1 % n1, r2 % n2]
    self_site = (r0 == 0) & (r1 == 0) & (r2 == 0)
    if n0 == 1:  # 2D: the lattice has one x-plane, dq0 = -1, 1 are not other blocks
        val = np.where(np.arange(-1, 2)[None, None, None, :, None, None, None, None, None] == 0, val, 0.0)
    hi = np.where(self_site, -np.inf, val).max(axis=-1)
    lo = np.where(self_site, np.inf, val).min(axis=-1)
    tc = 0.5 * (hi + lo)
    tw = 0.5 * (hi - lo)
    tw = tw + np.spacing(np.abs(tc) + tw)
    tc32 = tc.astype(np.float32).reshape(-1)
    w = (tw + np.abs(tc - tc.astype(np.float32).astype(np.float64))).reshape(-1)
    tw32 = w.astype(np.float32)
    low = tw32.astype(np.float64) < w
    tw32[low] = np.nextafter(tw32[low], np.float32(np.inf))
    assert tc32.size == b0 * b1 * b2 * 27 * nseg
    return tc32, tw32


def segment_maps(geo: Geometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seg0, segoff, segblk): segment a of block b is seg0[b] + segoff[a]; segblk[r] the block of r."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    q0, q1, q2 = np.meshgrid(np.arange(m0), np.arange(m1), np.arange(m2), indexing="ij")
    seg0 = (((q0 * b0) * n1 + q1 * b1) * m2 + q2).reshape(-1).astype(np.int64)
    a0, a1 = np.meshgrid(np.arange(b0), np.arange(b1), indexing="ij")
    segoff = ((a0 * n1 + a1) * m2).reshape(-1).astype(np.int64)
    segblk = np.empty(n0 * n1 * m2, dtype=np.int64)
    for a in segoff:
        segblk[seg0 + a] = np.arange(seg0.size)
    return seg0, segoff, segblk


# ---- numba loops ---------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _slack(E, Ef, smax, thmax, gamma, V, A):
    return _U4 * (E - Ef + 4.0) * (smax + thmax + abs(gamma) + V + A)


@numba.njit(cache=True, nogil=True)
def add_events(ev_site, ev_c, ev_d, lo, sites, d, k, geo):
    """Events lo .. lo + k - 1 = (sites[m], d[m]), with their coordinates ev_c[:, e] = (x0, x1, x2)."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    P = n1 * n2
    for m in range(k):
        x = sites[m]
        e = lo + m
        ev_site[e] = x
        ev_d[e] = d[m]
        x0 = x // P
        rest = x - x0 * P
        x1 = rest // n2
        ev_c[0, e] = x0
        ev_c[1, e] = x1
        ev_c[2, e] = rest - x1 * n2


@numba.njit(cache=True, nogil=True)
def add_bounds(ev_c, ev_d, e_lo, e_hi, geo, z_w):
    """S += d_e TC, V += |d_e| TW of every block (far field), nS += d_e NC, nV += |d_e| NW of every
    segment of the near blocks (their keys lowered to match) for the events e_lo .. e_hi - 1."""
    z = LazyArrays(*z_w)
    TC, TW, S, V = z.TC, z.TW, z.S, z.V
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    NB = m0 * m1 * m2
    nseg = b0 * b1
    for e in range(e_lo, e_hi):
        dv = ev_d[e]
        x0 = ev_c[0, e]
        x1 = ev_c[1, e]
        x2 = ev_c[2, e]
        qx0, p0 = x0 // b0, x0 % b0
        qx1, p1 = x1 // b1, x1 % b1
        qx2, p2 = x2 // b2, x2 % b2
        ph = ((p0 * b1 + p1) * b2 + p2) * NB
        a = abs(dv)
        for q0 in range(m0):
            dq0 = q0 - qx0
            if dq0 < 0:
                dq0 += m0
            for q1 in range(m1):
                dq1 = q1 - qx1
                if dq1 < 0:
                    dq1 += m1
                bt = ph + (dq0 * m1 + dq1) * m2
                bb = (q0 * m1 + q1) * m2
                h = m2 - qx2
                for t in range(h):
                    S[bb + qx2 + t] += dv * TC[bt + t]
                    V[bb + qx2 + t] += a * TW[bt + t]
                for t in range(qx2):
                    S[bb + t] += dv * TC[bt + h + t]
                    V[bb + t] += a * TW[bt + h + t]
        nph = ((p0 * b1 + p1) * b2 + p2) * 27 * nseg
        for d0 in range(-1, 2) if m0 > 1 else range(0, 1):
            q0 = (qx0 + d0) % m0
            for d1 in range(-1, 2):
                q1 = (qx1 + d1) % m1
                for d2 in range(-1, 2):
                    q2 = (qx2 + d2) % m2
                    b = (q0 * m1 + q1) * m2 + q2
                    nt = nph + ((d0 + 1) * 9 + (d1 + 1) * 3 + d2 + 1) * nseg
                    ku = z.keyU[b]
                    kd = z.keyD[b]
                    for aa in range(nseg):
                        r = z.seg0[b] + z.segoff[aa]
                        z.nS[r] += dv * z.NC[nt + aa]
                        z.nV[r] += a * z.NW[nt + aa]
                        ku = min(ku, z.umin[r] + z.su[r] + z.sv[r] - z.nS[r] - z.nV[r])
                        kd = min(kd, z.lmin[r] - z.su[r] + z.sv[r] + z.nS[r] - z.nV[r])
                    z.keyU[b] = ku
                    z.keyD[b] = kd


@numba.njit(cache=True, nogil=True, inline="always")
def _kernel_row(ev_c, e, i0, i1, o2, n0, n1, n2):
    """(start of the kernel row G(i0 - x0, i1 - x1, .), column o2 - x2) of event e, both periodic, for the
    segment whose first site is (i0, i1, o2)."""
    g0 = i0 - ev_c[0, e]
    if g0 < 0:
        g0 += n0
    g1 = i1 - ev_c[1, e]
    if g1 < 0:
        g1 += n1
    c = o2 - ev_c[2, e]
    if c < 0:
        c += n2
    return (g0 * n1 + g1) * n2, c


@numba.njit(cache=True, nogil=True)
def _add_events(s, g, geo, r, ev_c, ev_d, e_lo, e_hi):
    """s_j += d_e G(j - x_e) on the b2 sites of segment r, events e_lo .. e_hi - 1 in order (sparse._add's
    operation, so that without flushes the field is bitwise the eager sparse path's)."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    row = r // m2
    q2 = r - row * m2
    i0 = row // n1
    i1 = row - i0 * n1
    base = r * b2
    o2 = q2 * b2
    for e in range(e_lo, e_hi):
        f = e + PREFETCH
        if f < e_hi:
            pr, pc = _kernel_row(ev_c, f, i0, i1, o2, n0, n1, n2)
            _prefetch(g, pr + pc)
            _prefetch(g, pr + min(pc + b2 - 1, n2 - 1))
        dv = ev_d[e]
        pr, c = _kernel_row(ev_c, e, i0, i1, o2, n0, n1, n2)
        gr = pr + c
        h = n2 - c
        if h >= b2:
            for t in range(b2):
                s[base + t] += dv * g[gr + t]
        else:
            for t in range(h):
                s[base + t] += dv * g[gr + t]
            for t in range(h, b2):
                s[base + t] += dv * g[gr + t - n2]


@numba.njit(cache=True, nogil=True)
def _segment_stats(s, th, tu, b2, r, gamma, unstable, pos, do_scan):
    """(umin, lmin, smax, margin min, its first flat index, new pos) of segment r; with do_scan its
    unstable sites (|s_j + gamma| > th_j, the eager scan's test) to unstable[pos:]."""
    um = np.inf
    lm = np.inf
    sm = 0.0
    mm = np.inf
    mj = -1
    base = r * b2
    for t in range(b2):
        j = base + t
        v = s[j]
        tj = tu if tu > 0.0 else th[j]
        um = min(um, tj - v)
        lm = min(lm, tj + v)
        sm = max(sm, abs(v))
        x = v + gamma
        if tj - x < mm:
            mm = tj - x
            mj = j
        if do_scan and abs(x) > tj:
            unstable[pos] = j
            pos += 1
    return um, lm, sm, mm, mj, pos


class LazyArrays(NamedTuple):
    """The lazy path's arrays (lazyfield.LazyField holds them; a record, records.py).

    ev_site, ev_d   the events since the last flush (int64, float64), ev_c their (x0, x1, x2) (3 x cap)
    TC, TW          bound_tables (the far field, per block); NC, NW near_tables (per segment)
    S, V, keyU, keyD, smaxb    per block (module docstring)
    eb, umin, lmin, smax, su, sv, nS, nV   per segment
    seg0, segoff, segblk   the segments of block b: seg0[b] + segoff[a], a < b0 b1; the block of each
                    segment (segment_maps: the index arithmetic once, not in the loops)
    """

    ev_site: np.ndarray
    ev_c: np.ndarray
    ev_d: np.ndarray
    TC: np.ndarray
    TW: np.ndarray
    NC: np.ndarray
    NW: np.ndarray
    S: np.ndarray
    V: np.ndarray
    keyU: np.ndarray
    keyD: np.ndarray
    smaxb: np.ndarray
    eb: np.ndarray
    umin: np.ndarray
    lmin: np.ndarray
    smax: np.ndarray
    su: np.ndarray
    sv: np.ndarray
    nS: np.ndarray
    nV: np.ndarray
    seg0: np.ndarray
    segoff: np.ndarray
    segblk: np.ndarray


@numba.njit(cache=True, nogil=True)
def _sync_segment(s, th, tu, g, geo, z, Ef, E, r, b, gamma, unstable, pos, do_scan):
    """Sync segment r (of block b): its pending events added, its stats anew; returns (its margin min,
    the first index of it, pos)."""
    _add_events(s, g, geo, r, z.ev_c, z.ev_d, z.eb[r] - Ef, E - Ef)
    um, lm, sm, mm, mj, pos = _segment_stats(s, th, tu, geo.b2, r, gamma, unstable, pos, do_scan)
    z.umin[r] = um
    z.lmin[r] = lm
    z.smax[r] = sm
    z.su[r] = z.S[b]
    z.sv[r] = z.V[b]
    z.nS[r] = 0.0
    z.nV[r] = 0.0
    z.eb[r] = E
    return mm, mj, pos


@numba.njit(cache=True, nogil=True)
def _rekey(geo, z, b):
    ku = np.inf
    kd = np.inf
    sm = 0.0
    for a in range(geo.b0 * geo.b1):
        r = z.seg0[b] + z.segoff[a]
        ku = min(ku, z.umin[r] + z.su[r] + z.sv[r] - z.nS[r] - z.nV[r])
        kd = min(kd, z.lmin[r] - z.su[r] + z.sv[r] + z.nS[r] - z.nV[r])
        if z.smax[r] > sm:
            sm = z.smax[r]
    z.keyU[b] = ku
    z.keyD[b] = kd
    z.smaxb[b] = sm


@numba.njit(cache=True, nogil=True)
def failing_segments(geo, z_w, E, Ef, gamma, thmax, A, fail, failb):
    """The segments whose certificate fails at strain gamma into fail[:nf] (block order), their blocks
    into failb[:nb]; returns (nf, nb, the sum over them of pending events + 1). A block is looked into
    only when its key test fails (with twice the slack: it must fail whenever a segment of it does)."""
    z = LazyArrays(*z_w)
    nf = 0
    nb = 0
    pend = 0
    for b in range(z.S.size):
        Sb = z.S[b]
        Vb = z.V[b]
        sl = _slack(E, Ef, z.smaxb[b], thmax, gamma, Vb, A)
        if z.keyU[b] - Sb - Vb - 2.0 * sl - gamma <= 0.0 or z.keyD[b] + Sb - Vb - 2.0 * sl + gamma <= 0.0:
            n0 = nf
            for a in range(geo.b0 * geo.b1):
                r = z.seg0[b] + z.segoff[a]
                ds = Sb - z.su[r] + z.nS[r]
                dw = Vb - z.sv[r] + z.nV[r]
                if (z.umin[r] - ds - dw - sl - gamma <= 0.0
                        or z.lmin[r] + ds - dw - sl + gamma <= 0.0):
                    fail[nf] = r
                    nf += 1
                    pend += E - z.eb[r] + 1
            if nf > n0:
                failb[nb] = b
                nb += 1
    return nf, nb, pend


@numba.njit(cache=True, nogil=True)
def sync_segments(s, th, tu, g, geo, z_w, Ef, E, fail, nf, failb, nb, gamma, unstable, pos, do_scan):
    """Sync fail[:nf] (unstable sites to unstable[pos:] with do_scan), re-key their blocks failb[:nb];
    returns pos."""
    z = LazyArrays(*z_w)
    for i in range(nf):
        r = fail[i]
        _, _, pos = _sync_segment(s, th, tu, g, geo, z, Ef, E, r, z.segblk[r], gamma, unstable,
                                  pos, do_scan)
    for i in range(nb):
        _rekey(geo, z, failb[i])
    return pos


@numba.njit(cache=True, nogil=True)
def sync_sources(s, th, tu, g, geo, z_w, Ef, E, sites, k):
    """Sync the segments of sites[:k] (this step's sources: the tables leave a source's own site out),
    re-key their blocks; returns the sum of their pending events."""
    z = LazyArrays(*z_w)
    dummy = np.zeros(1, dtype=np.int64)
    pend = 0
    for i in range(k):
        r = sites[i] // geo.b2
        if z.eb[r] != E:
            pend += E - z.eb[r]
            b = z.segblk[r]
            _sync_segment(s, th, tu, g, geo, z, Ef, E, r, b, 0.0, dummy, 0, False)
            _rekey(geo, z, b)
    return pend


@numba.njit(cache=True, nogil=True)
def all_stats(s, th, tu, geo, z_w, E, src):
    """Every segment exact at E, S = V = 0 (after a reset or a flush), s = src first (a flush's copy of
    sf, fused with the stats pass; src may be s)."""
    z = LazyArrays(*z_w)
    b2 = geo.b2
    for r in range(z.eb.size):
        um = np.inf
        lm = np.inf
        sm = 0.0
        if tu > 0.0:
            for j in range(r * b2, r * b2 + b2):
                v = src[j]
                s[j] = v
                um = min(um, tu - v)
                lm = min(lm, tu + v)
                sm = max(sm, abs(v))
        else:
            for j in range(r * b2, r * b2 + b2):
                v = src[j]
                s[j] = v
                um = min(um, th[j] - v)
                lm = min(lm, th[j] + v)
                sm = max(sm, abs(v))
        z.umin[r] = um
        z.lmin[r] = lm
        z.smax[r] = sm
        z.su[r] = 0.0
        z.sv[r] = 0.0
        z.nS[r] = 0.0
        z.nV[r] = 0.0
        z.eb[r] = E
    for b in range(z.S.size):
        z.S[b] = 0.0
        z.V[b] = 0.0
        _rekey(geo, z, b)


@numba.njit(cache=True, nogil=True)
def fold_thresholds(s, th, sites, k, geo, z_w):
    """New thresholds of sites[:k] (whose segments are exact now) folded into the minima and keys."""
    z = LazyArrays(*z_w)
    b2 = geo.b2
    for i in range(k):
        j = sites[i]
        r = j // b2
        b = z.segblk[r]
        t = th[j]
        if t - s[j] < z.umin[r]:
            z.umin[r] = t - s[j]
        if t + s[j] < z.lmin[r]:
            z.lmin[r] = t + s[j]
        z.keyU[b] = min(z.keyU[b], z.umin[r] + z.su[r] + z.sv[r] - z.nS[r] - z.nV[r])
        z.keyD[b] = min(z.keyD[b], z.lmin[r] - z.su[r] + z.sv[r] + z.nS[r] - z.nV[r])


@numba.njit(cache=True, nogil=True)
def trigger(s, th, tu, g, geo, z_w, Ef, E, gamma, thmax, A, cand, candlb, blb):
    """(i*, margin): i* = argmin_j (th_j - (s_j + gamma)), first flat index on ties, syncing only the
    segments that can hold it (module docstring), best first: the segment of the smallest lower bound,
    then the candidate blocks (lower bound <= its exact minimum) in increasing order of their lower
    bounds until the next one's bound exceeds the smallest exact margin found, and in each the segments
    whose bound does not. Returns (i*, its margin, the segments synced, the sum of their pending events,
    the candidate blocks)."""
    z = LazyArrays(*z_w)
    nseg = geo.b0 * geo.b1
    best = np.inf
    b1 = 0
    for b in range(z.S.size):  # every block's lower bound once (blb), its minimum
        lb = z.keyU[b] - z.S[b] - z.V[b] - 2.0 * _slack(E, Ef, z.smaxb[b], thmax, gamma, z.V[b], A)
        blb[b] = lb
        if lb < best:
            best = lb
            b1 = b
    sl = _slack(E, Ef, z.smaxb[b1], thmax, gamma, z.V[b1], A)
    r1 = z.seg0[b1]
    best = np.inf
    for a in range(nseg):
        r = z.seg0[b1] + z.segoff[a]
        lb = z.umin[r] - (z.S[b1] - z.su[r] + z.nS[r]) - (z.V[b1] - z.sv[r] + z.nV[r]) - sl
        if lb < best:
            best = lb
            r1 = r
    dummy = np.zeros(1, dtype=np.int64)
    synced = 0
    pend = 0
    if z.eb[r1] != E:
        synced += 1
        pend += E - z.eb[r1]
    m1, j1, _ = _sync_segment(s, th, tu, g, geo, z, Ef, E, r1, b1, gamma, dummy, 0, False)
    _rekey(geo, z, b1)
    blb[b1] = -np.inf  # its other segments are looked at below
    nc = 0
    for b in range(z.S.size):  # the candidate blocks, then best first by their lower bounds
        if blb[b] - gamma <= m1:
            cand[nc] = b
            candlb[nc] = blb[b]
            nc += 1
    order = np.argsort(candlb[:nc], kind="mergesort")
    bi, bm = j1, m1
    for i in range(nc):
        b = cand[order[i]]
        if blb[b] - gamma > bm:
            break
        Sb = z.S[b]
        Vb = z.V[b]
        sl = _slack(E, Ef, z.smaxb[b], thmax, gamma, Vb, A)
        for a in range(nseg):
            r = z.seg0[b] + z.segoff[a]
            if r == r1 or z.umin[r] - (Sb - z.su[r] + z.nS[r]) - (Vb - z.sv[r] + z.nV[r]) - sl - gamma > bm:
                continue
            if z.eb[r] != E:
                synced += 1
                pend += E - z.eb[r]
            mm, mj, _ = _sync_segment(s, th, tu, g, geo, z, Ef, E, r, b, gamma, dummy, 0, False)
            if mm < bm or (mm == bm and mj < bi):
                bm = mm
                bi = mj
        _rekey(geo, z, b)
    return bi, bm, synced, pend, nc
