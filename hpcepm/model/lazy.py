"""The lazy path: an exact AQS step that touches only the blocks whose stability it can change
(issue 25; the measurement behind it: docs/LAZY.md; the invariant: docs/MODEL.md, "The lazy path").

The lattice (n0, n1, n2) = (1, L, L) in 2D, (L, L, L) in 3D is cut into blocks of (b0, b1, b2) sites
((1, B, B), (B, B, B)); block q = (q0, q1, q2) holds the sites q_a b_a .. q_a b_a + b_a - 1. The events
(site x_e, increment d_e) since the last flush are kept in order, e = Ef .. E - 1. Per block:

    eb_b          events synced into the block: s_j (j in b) = the field after events 0 .. eb_b - 1
    umin_b        min_{j in b} (th_j - s_j),  lmin_b = min (th_j + s_j),  smax_b = max |s_j|   (at sync)
    up_b, dn_b    bounds of the rise and fall of any s_j of b over the events eb_b .. E - 1:
                  up_b = sum_e |d_e| T_{+sign d_e}(b, x_e),  dn_b = sum_e |d_e| T_{-sign d_e}(b, x_e)
                  T_{+-}(b, x) = max_{j in b} max(+-G(j - x), 0)   (bound_tables: a box maximum of G+-)

Invariant (exactness): a block that is not synced holds no unstable site and no site of smaller margin
than its lower bound, because for every j in b

    th_j - (s_j + gamma) >= umin_b - up_b - slack_b - gamma,   th_j + (s_j + gamma) >= lmin_b - dn_b - slack_b + gamma
    slack_b = 4 u (E - eb_b + 4) (smax_b + thmax + |gamma| + up_b + dn_b),   u = 2^-53

where slack_b covers the rounding of the deferred sum (E - eb_b terms), of the bounds' own sums and of
the comparison (thmax: the largest threshold so far). A step therefore finds every unstable site by
syncing (adding the pending events, then scanning) only the blocks that fail one of the two tests, and the
next trigger (the smallest margin, first flat index on ties) among the blocks whose lower bound is at or
below the exact minimum of the block with the smallest lower bound.

A sync adds the pending events to each site in event order with the eager sparse path's own operation
(s_j += d_e G(j - x_e), sparse._add): without flushes the field is bitwise the eager sparse-only one. A
flush (one FFT of every pending event onto the field at the last flush, sf, then s = sf: no event is
counted twice) makes every block exact; it runs every `period` events and whenever a step's bound
updates or syncs would cost more than it (the cost weights below: fixed, so the path's decisions, hence
its bits, are a function of the state alone, never of timing or of the thread count).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from .kernel import make_kernel

# Below these sizes the eager path is kept (the measured switch: benchmarks/lazy_engine.py, README).
LAZY_MIN_L = {2: 512, 3: 64}
BLOCK_SIDE = {2: 8, 3: 4}
# A flush every N / PERIOD_DIV events (docs/LAZY.md: N/1024 best in site operations, N/256 in seconds).
PERIOD_DIV = 512
# Cost weights in units of one eager kernel-term add per site (docs/LAZY.md, "what an operation costs"):
# a flush ~ an FFT step, a sync's add, a bound update per block and event.
FLUSH_COST = 40.0
SYNC_COST = 3.0
BOUND_COST = 2.0
REVISION = 1  # of the path's decisions and bits: joins the model's identity (engine.path_params)
_U4 = 4.0 * 2.0 ** -53


def lazy_refusal(dim: int, L: int, precision: str) -> str:
    """Why the lazy path cannot run an L^dim lattice in `precision` ('' when it can)."""
    if precision != "float64":
        return "the lazy path is float64 only (the float32 slack after 1000 pending events is ~3e-3)"
    B = BLOCK_SIDE[dim]
    if L % B or L < 2 * B:
        return f"L = {L} is not a multiple of the block side {B} (at least 2 blocks per axis)"
    return ""


def chooses_lazy(dim: int, L: int, precision: str) -> bool:
    """The engine's default path: lazy from LAZY_MIN_L on, where it can run."""
    return L >= LAZY_MIN_L[dim] and not lazy_refusal(dim, L, precision)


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
    """(TP, TM), flat: T[p, dq] = max_{t in box} max(+-G(b dq - p + t), 0) for the source phase
    p = x mod b (per axis) and the block offset dq = q - x // b (mod m): the bound of one unit event at x
    on block q, contiguous in dq for each phase. Index ((p0 b1 + p1) b2 + p2) NB + (dq0 m1 + dq1) m2 + dq2."""
    n = (geo.n0, geo.n1, geo.n2)
    b = (geo.b0, geo.b1, geo.b2)
    m = (geo.m0, geo.m1, geo.m2)
    g3 = np.asarray(g, dtype=np.float64).reshape(n)
    out = []
    for sign in (1.0, -1.0):
        a = np.maximum(sign * g3, 0.0)
        for ax in range(3):  # box max over [o, o + b) on each axis in turn (periodic)
            acc = a.copy()
            for t in range(1, b[ax]):
                np.maximum(acc, np.roll(a, -t, axis=ax), out=acc)
            a = acc
        idx = [(b[ax] * np.arange(m[ax])[None, :] - np.arange(b[ax])[:, None]) % n[ax] for ax in range(3)]
        T = a[idx[0][:, None, None, :, None, None], idx[1][None, :, None, None, :, None],
              idx[2][None, None, :, None, None, :]]
        out.append(np.ascontiguousarray(T).reshape(-1))
    return out[0], out[1]


# ---- numba loops ---------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _slack(E, eb, smax, thmax, gamma, up, dn):
    return _U4 * (E - eb + 4.0) * (smax + thmax + abs(gamma) + up + dn)


@numba.njit(cache=True, nogil=True)
def add_bounds(ev_site, ev_d, e_lo, e_hi, geo, TP, TM, up, dn):
    """up, dn of every block += the bounds of the events e_lo .. e_hi - 1 (module docstring)."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    NB = m0 * m1 * m2
    for e in range(e_lo, e_hi):
        x = ev_site[e]
        dv = ev_d[e]
        x2 = x % n2
        x1 = (x // n2) % n1
        x0 = x // (n1 * n2)
        qx0, p0 = x0 // b0, x0 % b0
        qx1, p1 = x1 // b1, x1 % b1
        qx2, p2 = x2 // b2, x2 % b2
        ph = ((p0 * b1 + p1) * b2 + p2) * NB
        a = abs(dv)
        if dv >= 0.0:
            tr, tf = TP, TM
        else:
            tr, tf = TM, TP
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
                    up[bb + qx2 + t] += a * tr[bt + t]
                    dn[bb + qx2 + t] += a * tf[bt + t]
                for t in range(qx2):
                    up[bb + t] += a * tr[bt + h + t]
                    dn[bb + t] += a * tf[bt + h + t]


@numba.njit(cache=True, nogil=True)
def failing_blocks(umin, lmin, smax, up, dn, eb, E, gamma, thmax, fail):
    """The blocks whose certificate fails at strain gamma, in increasing order, into fail; returns
    (their count, the sum over them of the pending events, the sync's adds per site)."""
    nf = 0
    pend = 0
    for b in range(umin.size):
        sl = _slack(E, eb[b], smax[b], thmax, gamma, up[b], dn[b])
        if umin[b] - up[b] - sl - gamma <= 0.0 or lmin[b] - dn[b] - sl + gamma <= 0.0:
            fail[nf] = b
            nf += 1
            pend += E - eb[b] + 1
    return nf, pend


@numba.njit(cache=True, nogil=True)
def _add_event(s, g, geo, o0, o1, o2, x, dv):
    """s_j += dv G(j - x) on the block of origin (o0, o1, o2), row by row (sparse._add's operation)."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    x2 = x % n2
    x1 = (x // n2) % n1
    x0 = x // (n1 * n2)
    c = o2 - x2
    if c < 0:
        c += n2
    h = n2 - c
    if h > b2:
        h = b2
    for a0 in range(b0):
        g0 = o0 + a0 - x0
        if g0 < 0:
            g0 += n0
        for a1 in range(b1):
            g1 = o1 + a1 - x1
            if g1 < 0:
                g1 += n1
            gr = (g0 * n1 + g1) * n2
            sr = ((o0 + a0) * n1 + o1 + a1) * n2 + o2
            for t in range(h):
                s[sr + t] += dv * g[gr + c + t]
            for t in range(h, b2):
                s[sr + t] += dv * g[gr + c + t - n2]


@numba.njit(cache=True, nogil=True)
def _stats(s, th, tu, geo, b, gamma, unstable, pos, do_scan):
    """(umin, lmin, smax, margin min, its first flat index, new pos) of block b; with do_scan its unstable
    sites (|s_j + gamma| > th_j, the eager scan's test) to unstable[pos:] in row order."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    q0 = b // (m1 * m2)
    q1 = (b // m2) % m1
    q2 = b % m2
    o0, o1, o2 = q0 * b0, q1 * b1, q2 * b2
    um = np.inf
    lm = np.inf
    sm = 0.0
    mm = np.inf
    mj = -1
    for a0 in range(b0):
        for a1 in range(b1):
            sr = ((o0 + a0) * n1 + o1 + a1) * n2 + o2
            for t in range(b2):
                j = sr + t
                v = s[j]
                tj = tu if tu > 0.0 else th[j]
                if tj - v < um:
                    um = tj - v
                if tj + v < lm:
                    lm = tj + v
                if abs(v) > sm:
                    sm = abs(v)
                x = v + gamma
                if tj - x < mm:
                    mm = tj - x
                    mj = j
                if do_scan and abs(x) > tj:
                    unstable[pos] = j
                    pos += 1
    return um, lm, sm, mm, mj, pos


@numba.njit(cache=True, nogil=True)
def sync_blocks(s, th, tu, g, geo, ev_site, ev_d, Ef, E, eb, blocks, nbl, umin, lmin, smax, up, dn,
                gamma, unstable, pos, do_scan):
    """Sync blocks[:nbl]: add each one's pending events (eb_b .. E - 1, in order), then scan it (its
    stats anew, up = dn = 0, eb = E; with do_scan its unstable sites to unstable[pos:]). Returns pos."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    for i in range(nbl):
        b = blocks[i]
        q0 = b // (m1 * m2)
        q1 = (b // m2) % m1
        q2 = b % m2
        o0, o1, o2 = q0 * b0, q1 * b1, q2 * b2
        for e in range(eb[b] - Ef, E - Ef):
            _add_event(s, g, geo, o0, o1, o2, ev_site[e], ev_d[e])
        um, lm, sm, mm, mj, pos = _stats(s, th, tu, geo, b, gamma, unstable, pos, do_scan)
        umin[b] = um
        lmin[b] = lm
        smax[b] = sm
        up[b] = 0.0
        dn[b] = 0.0
        eb[b] = E
    return pos


@numba.njit(cache=True, nogil=True)
def all_stats(s, th, tu, geo, umin, lmin, smax, up, dn, eb, E):
    """Every block exact at E (after a reset or a flush): stats from s, no pending bound."""
    dummy = np.zeros(1, dtype=np.int64)
    for b in range(umin.size):
        um, lm, sm, mm, mj, _ = _stats(s, th, tu, geo, b, 0.0, dummy, 0, False)
        umin[b] = um
        lmin[b] = lm
        smax[b] = sm
        up[b] = 0.0
        dn[b] = 0.0
        eb[b] = E


@numba.njit(cache=True, nogil=True)
def fold_thresholds(s, th, sites, k, geo, umin, lmin):
    """New thresholds of sites[:k] (whose blocks are exact now) folded into their blocks' minima."""
    n0, n1, n2, b0, b1, b2, m0, m1, m2 = geo
    for i in range(k):
        j = sites[i]
        x2 = j % n2
        x1 = (j // n2) % n1
        x0 = j // (n1 * n2)
        b = ((x0 // b0) * m1 + x1 // b1) * m2 + x2 // b2
        t = th[j]
        if t - s[j] < umin[b]:
            umin[b] = t - s[j]
        if t + s[j] < lmin[b]:
            lmin[b] = t + s[j]


@numba.njit(cache=True, nogil=True)
def trigger(s, th, tu, g, geo, ev_site, ev_d, Ef, E, eb, umin, lmin, smax, up, dn, gamma, thmax, cand):
    """(i*, margin): i* = argmin_j (th_j - (s_j + gamma)), first flat index on ties, syncing only the
    blocks that can hold it (module docstring); returns (i*, its margin, the blocks synced, the sum of
    their pending events)."""
    NB = umin.size
    best = np.inf
    b1 = 0
    for b in range(NB):
        lb = umin[b] - up[b] - _slack(E, eb[b], smax[b], thmax, gamma, up[b], dn[b])
        if lb < best:
            best = lb
            b1 = b
    dummy = np.zeros(1, dtype=np.int64)
    cand[0] = b1
    synced = 0
    pend = 0
    if eb[b1] != E:
        pend += E - eb[b1]
        sync_blocks(s, th, tu, g, geo, ev_site, ev_d, Ef, E, eb, cand, 1, umin, lmin, smax, up, dn,
                    gamma, dummy, 0, False)
        synced += 1
    um, lm, sm, m1, j1, _ = _stats(s, th, tu, geo, b1, gamma, dummy, 0, False)
    nc = 0
    for b in range(NB):  # the lower bounds before any sync of this search (b1's is now its exact min)
        if b == b1:
            continue
        lb = umin[b] - up[b] - _slack(E, eb[b], smax[b], thmax, gamma, up[b], dn[b])
        if lb - gamma <= m1:
            cand[nc] = b
            nc += 1
    need = 0
    for i in range(nc):
        if eb[cand[i]] != E:
            pend += E - eb[cand[i]]
            cand[need] = cand[i]
            need += 1
    # the exact ones among the candidates are scanned below without a sync
    sync_blocks(s, th, tu, g, geo, ev_site, ev_d, Ef, E, eb, cand, need, umin, lmin, smax, up, dn,
                gamma, dummy, 0, False)
    synced += need
    bi, bm = j1, m1
    for b in range(NB):
        if b == b1:
            continue
        lb = umin[b] - up[b] - _slack(E, eb[b], smax[b], thmax, gamma, up[b], dn[b])
        if eb[b] == E and lb - gamma <= bm:  # exact blocks whose minimum can beat bm (the synced ones too)
            um, lm, sm, mm, mj, _ = _stats(s, th, tu, geo, b, gamma, dummy, 0, False)
            if mm < bm or (mm == bm and mj < bi):
                bm = mm
                bi = mj
    return bi, bm, synced, pend
