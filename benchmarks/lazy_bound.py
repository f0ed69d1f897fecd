"""Measure first (issue 25, step 1): what a lazy, block-bounded AQS step would touch, on the real engine.

    python -m benchmarks.lazy_bound --quick                2D L 64, 128; 3D L 16 (seconds)
    python -m benchmarks.lazy_bound --sizes 2:512,2:1024 --samples 3 [--json out.json]
    python -m benchmarks.lazy_bound --sizes 2:2048 --samples 1 --bounds exact_signed,pair_abs

Each sample is the campaign's: the paper job's seed convention (hpcepm.job.tasks.make_task with the seed
of jobs/paper-2d.yaml or paper-3d.yaml), stop dn_final, gamma_max 2, dgamma 0.01, float64, and R near
R_c(L) from the paper's fit (R_c(N) = 0.35 - 0.61 N^-0.14 in 2D, 0.5 - 1.29 N^-0.15 in 3D, rounded to
the jobs' 0.01 grid; --R overrides). The engine runs its own steps (hpcepm.model.engine.Simulation with
fast = False, the Python step loop, which a test of the engine pins bitwise to the numba loop); a thin
subclass here (`Recording`) sees every step: its yielding sites, their plastic increments d and the
field after it. Nothing in hpcepm/model is changed (no hook: the model hash and the numba cache stay).

The lazy scheme whose work is counted (docs/LAZY.md has the design and why), per configuration
(bound kind, block side B, flush period P):

    blocks       the lattice in blocks of B^D sites; per block b: Umin_b = min_j (th_j - s_j) and
                 Lmin_b = min_j (th_j + s_j) at its last sync (the offset-free margins to +th and -th),
                 E_b the event count at that sync, and two bounds up_b, dn_b
    one event    (site x, increment d): for every block, up_b += |d| T+(b, x), dn_b += |d| T-(b, x)
                 (sign-aware: d G(j - x) raises s_j where sign(d) G > 0, lowers it elsewhere), with
                     T+(b, x) = max_{j in b} max(+-G(j - x), 0)   (the sign by d)
                 tables: 'exact_signed' exact over the source site (a box max of G+ and G-, N entries
                 each), 'pair_signed' worst over the source's block (N / B^D entries), 'pair_abs' worst
                 over the block pair of |G| added to both up and dn (the issue's crude estimate)
    certified    no site of b is unstable while
                     Umin_b - up_b - slack_b - gamma > 0   and   Lmin_b - dn_b - slack_b + gamma > 0,
                     slack_b = 8 u (E - E_b + log2 N) (S + up_b + dn_b),  u = 2^-53, S = 2 + 2 gamma_max
                 (the rounding of the deferred sum of E - E_b terms and of the bound's own sum)
    after a step every block failing the test is synced (made exact: its E - E_b pending events added,
                 then scanned), unless that costs more than a flush, or P events passed since the last
                 flush: then a flush (one FFT of every pending event, every block exact)
    trigger      the block b1 of the smallest lower bound Umin_b - up_b - slack_b is synced, then every
                 block whose lower bound is <= b1's exact minimum (the true minimum is among them);
                 the load is a uniform shift of gamma (O(1))

Work, in site operations (one kernel-term add or one scan of one site = 1; an FFT step = F per site):

    eager        sparse step of k sites: (k + 1) N;  FFT step (k > k_star): F N
    lazy         bound: 2 NB per event;  check: NB per step;  sync: B^D (pending + 1) per block;
                 trigger search: 2 NB + its syncs;  flush: (F + 1) N + NB      (NB = N / B^D blocks)

F = --fft-passes (default 30, the issue's convention); the table also gives the gain with F and the
scan's weight from the packaged calibration's unit times (hpcepm/plan/calibration.json: F = fft / site,
a scan pass = sparse1 / site - 1 site-adds). Verification, on every step and trigger of every
configuration, against the engine's exact field: 'viol' counts deferred blocks whose exact minimum
margin is below its certified lower bound (a bug in the bound), 'missed' the sites of the next step's
unstable set (or the trigger) that fall in a block left deferred; with --site-check (tests, --quick) every
deferred site's displacement since its block's sync is checked against up_b, dn_b as well. Both must be
0; --bound-scale 0.5 plants a bug (bounds halved) that the checks must catch.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numba
import numpy as np

from hpcepm.model.engine import Simulation
from hpcepm.model.kernel import make_kernel
from hpcepm.model.propagator import Propagator
from hpcepm.model.sample import SampleParams

JOB_SEED = {2: 2204106832, 3: 2204106833}  # jobs/paper-2d.yaml, paper-3d.yaml
RC_FIT = {2: (0.35, 0.61, 0.14), 3: (0.5, 1.29, 0.15)}  # R_c(N) = a - b N^-c (the paper's fit)
BLOCKS = {2: (8, 16, 32), 3: (4, 8)}
# periodic flush after P events: absolute, or 'N/q' (N = L^D sites); 0: none (a flush only where it is
# cheaper than the syncs a step or a trigger needs)
PERIODS = ("N/256", "N/64", "N/16", "0")
BOUNDS = ("exact_signed", "pair_signed", "pair_abs")
QUICK = ((2, 64), (2, 128), (3, 16))
PARTS = ("bound", "check", "sync", "trigger", "flush")
FFT_PASSES = 30.0  # the convention: an FFT step costs ~30 lattice passes
U64 = 2.0**-53
U32 = 2.0**-24
SLACK_C = 8.0


def rc_fit(dim: int, L: int) -> float:
    """R_c(N) = a - b N^-c of the paper's fit, N = L^dim."""
    a, b, c = RC_FIT[dim]
    return a - b * float(L) ** (-c * dim)


def default_R(dim: int, L: int) -> float:
    return round(rc_fit(dim, L), 2)


def sample_params(dim: int, L: int, R: float, stop: str = "dn_final") -> SampleParams:
    return SampleParams(dim=dim, L=L, R=R, gamma_max=2.0, dgamma=0.01, stop=stop)


def sample_seed(p: SampleParams, sample: int) -> np.random.SeedSequence:
    from hpcepm.job.tasks import make_task

    return make_task(p, JOB_SEED[p.dim], sample).seed


# ---- bound tables ------------------------------------------------------------------------------------


def _geometry(dim: int, L: int, B: int) -> tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, ...]]:
    """(lattice (n0, n1, n2), block (b0, b1, b2), blocks per axis (m0, m1, m2)); 2D is (1, L, L)."""
    if L % B:
        raise ValueError(f"block side {B} must divide L = {L}")
    n = (1, L, L) if dim == 2 else (L, L, L)
    b = (1, B, B) if dim == 2 else (B, B, B)
    return n, b, tuple(ni // bi for ni, bi in zip(n, b, strict=True))


def _window_max(a: np.ndarray, b: tuple[int, ...], sign: int) -> np.ndarray:
    """out[r] = max over o in [0, b)^3 of a[r + sign * o] (periodic; separable per axis)."""
    out = a
    for ax, w in enumerate(b):
        acc = out.copy()
        for t in range(1, w):
            np.maximum(acc, np.roll(out, -sign * t, axis=ax), out=acc)
        out = acc
    return out


def bound_tables(dim: int, L: int, B: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(T+, T-) flat float64 tables of the bound kind (module docstring). exact_signed: indexed by the
    displacement r = (origin of b) - x mod L (N entries); pair_*: by the block offset (N / B^D)."""
    n, b, m = _geometry(dim, L, B)
    g = make_kernel(dim, L).g.reshape(n)
    if kind == "pair_abs":
        gp = gn = np.abs(g)
    else:
        gp, gn = np.maximum(g, 0.0), np.maximum(-g, 0.0)
    xp, xn = _window_max(gp, b, +1), _window_max(gn, b, +1)
    if kind == "exact_signed":
        return np.ascontiguousarray(xp.reshape(-1)), np.ascontiguousarray(xn.reshape(-1))
    if kind not in ("pair_signed", "pair_abs"):
        raise ValueError(f"bound kind must be one of {', '.join(BOUNDS)}, got {kind!r}")
    # worst over the source's block: max over p in [0, b) of X[offset * b - p]
    yp, yn = _window_max(xp, b, -1), _window_max(xn, b, -1)
    sl = tuple(slice(0, ni, bi) for ni, bi in zip(n, b, strict=True))
    return np.ascontiguousarray(yp[sl].reshape(-1)), np.ascontiguousarray(yn[sl].reshape(-1))


# ---- numba kernels of the bookkeeping -----------------------------------------------------------------


@numba.njit(cache=True)
def block_extrema(s, th, n0, n1, n2, b0, b1, b2, m1, m2, eu, el):
    """eu[b] = min_j (th_j - s_j), el[b] = min_j (th_j + s_j) over every block b, in float64."""
    eu[:] = np.inf
    el[:] = np.inf
    for x0 in range(n0):
        c0 = x0 // b0
        for x1 in range(n1):
            c1 = x1 // b1
            base = (x0 * n1 + x1) * n2
            for c2 in range(n2 // b2):
                blk = (c0 * m1 + c1) * m2 + c2
                mu = eu[blk]
                ml = el[blk]
                for z in range(c2 * b2, c2 * b2 + b2):
                    t = np.float64(th[base + z])
                    v = np.float64(s[base + z])
                    mu = min(mu, t - v)
                    ml = min(ml, t + v)
                eu[blk] = mu
                el[blk] = ml


@numba.njit(cache=True)
def coarsen(fu, fl, fm0, fm1, fm2, r0, r1, r2, cu, cl):
    """Minima of blocks r0 x r1 x r2 times larger: fine (fm0, fm1, fm2) blocks -> coarse ones."""
    cu[:] = np.inf
    cl[:] = np.inf
    cm1, cm2 = fm1 // r1, fm2 // r2
    for a in range(fm0):
        for b in range(fm1):
            for c in range(fm2):
                f = (a * fm1 + b) * fm2 + c
                k = ((a // r0) * cm1 + b // r1) * cm2 + c // r2
                cu[k] = min(cu[k], fu[f])
                cl[k] = min(cl[k], fl[f])


@numba.njit(cache=True, inline="always")
def _add_signed(up, dn, b, a, gp, gn, pos):
    """Block b's bounds of one event of size a: a rise by a G+ and a fall by a G- for d > 0, swapped for
    d < 0 (the kernel's positive part raises the field where d > 0 and lowers it where d < 0)."""
    if pos:
        up[b] += a * gp
        dn[b] += a * gn
    else:
        up[b] += a * gn
        dn[b] += a * gp


@numba.njit(cache=True)
def bound_update(sites, d, k, exact, n0, n1, n2, b0, b1, b2, m0, m1, m2, tpos, tneg, scale, up, dn):
    """up_b, dn_b += the bound of each event (sites[m], d[m]) on every block (module docstring)."""
    for m in range(k):
        x = sites[m]
        x2 = x % n2
        x1 = (x // n2) % n1
        x0 = x // (n1 * n2)
        dm = d[m]
        a = abs(dm) * scale
        pos = dm > 0.0
        if exact:
            for c0 in range(m0):
                r0 = c0 * b0 - x0
                if r0 < 0:
                    r0 += n0
                for c1 in range(m1):
                    r1 = c1 * b1 - x1
                    if r1 < 0:
                        r1 += n1
                    row = (r0 * n1 + r1) * n2
                    blk0 = (c0 * m1 + c1) * m2
                    for c2 in range(m2):
                        r2 = c2 * b2 - x2
                        if r2 < 0:
                            r2 += n2
                        gp = tpos[row + r2]
                        gn = tneg[row + r2]
                        _add_signed(up, dn, blk0 + c2, a, gp, gn, pos)
        else:
            q0, q1, q2 = x0 // b0, x1 // b1, x2 // b2
            for c0 in range(m0):
                o0 = c0 - q0
                if o0 < 0:
                    o0 += m0
                for c1 in range(m1):
                    o1 = c1 - q1
                    if o1 < 0:
                        o1 += m1
                    row = (o0 * m1 + o1) * m2
                    blk0 = (c0 * m1 + c1) * m2
                    for c2 in range(m2):
                        o2 = c2 - q2
                        if o2 < 0:
                            o2 += m2
                        gp = tpos[row + o2]
                        gn = tneg[row + o2]
                        _add_signed(up, dn, blk0 + c2, a, gp, gn, pos)


@numba.njit(cache=True)
def slacks(up, dn, eb, E, lg, S, u, out):
    """slack_b = 8 u (E - E_b + log2 N) (S + up_b + dn_b): the rounding of the deferred sums."""
    for b in range(up.size):
        out[b] = 8.0 * u * (E - eb[b] + lg) * (S + up[b] + dn[b])


@numba.njit(cache=True)
def step_check(umin, lmin, up, dn, slack, eb, E, gamma, bsites, fail):
    """Mark the blocks whose certificate fails after a step; returns (count, their sync cost)."""
    nf = 0
    cost = 0
    for b in range(umin.size):
        f = (umin[b] - up[b] - slack[b] - gamma <= 0.0) or (lmin[b] - dn[b] - slack[b] + gamma <= 0.0)
        fail[b] = f
        if f:
            nf += 1
            cost += bsites * (E - eb[b] + 1)
    return nf, cost


@numba.njit(cache=True)
def trigger_select(umin, up, slack, eb, E, eu, bsites, fail):
    """The trigger search: b1 = argmin lower bound, then every block with lower bound <= b1's exact min.
    Marks the non-fresh ones to sync; returns (count, their sync cost)."""
    b1 = 0
    lb1 = np.inf
    for b in range(umin.size):
        lb = umin[b] - up[b] - slack[b]
        if lb < lb1:
            lb1 = lb
            b1 = b
    m1 = eu[b1]
    nf = 0
    cost = 0
    for b in range(umin.size):
        f = eb[b] != E and umin[b] - up[b] - slack[b] <= m1
        fail[b] = f
        if f:
            nf += 1
            cost += bsites * (E - eb[b] + 1)
    return nf, cost


@numba.njit(cache=True)
def apply_sync(fail, all_, umin, lmin, up, dn, eb, E, eu, el):
    for b in range(umin.size):
        if all_ or fail[b]:
            umin[b] = eu[b]
            lmin[b] = el[b]
            up[b] = 0.0
            dn[b] = 0.0
            eb[b] = E


@numba.njit(cache=True)
def verify_blocks(umin, lmin, up, dn, slack, eb, E, eu, el, scale_check):
    """Deferred blocks (E_b != E) whose exact minimum margin is below the certified lower bound."""
    v = 0
    for b in range(umin.size):
        if eb[b] != E:
            if eu[b] < umin[b] - up[b] - slack[b] or el[b] < lmin[b] - dn[b] - slack[b]:
                v += 1
    return v


@numba.njit(cache=True)
def missed_sites(sites, k, eb, E, n1, n2, b0, b1, b2, m1, m2):
    """How many of sites[:k] lie in a block that is not fresh (E_b != E)."""
    c = 0
    for m in range(k):
        x = sites[m]
        blk = (((x // (n1 * n2)) // b0) * m1 + ((x // n2) % n1) // b1) * m2 + (x % n2) // b2
        if eb[blk] != E:
            c += 1
    return c


@numba.njit(cache=True)
def site_check(s, ssync, fresh_all, fail, eb, E, up, dn, slack, n0, n1, n2, b0, b1, b2, m1, m2):
    """Per-site displacement since the block's sync against (up_b, dn_b) on every block with pending
    events; then ssync is refreshed on the blocks synced now (fail, or all when fresh_all). Returns
    the violations."""
    v = 0
    for x0 in range(n0):
        for x1 in range(n1):
            base = (x0 * n1 + x1) * n2
            for z in range(n2):
                j = base + z
                blk = ((x0 // b0) * m1 + x1 // b1) * m2 + z // b2
                if eb[blk] != E:
                    ch = np.float64(s[j]) - ssync[j]
                    if ch > up[blk] + slack[blk] or -ch > dn[blk] + slack[blk]:
                        v += 1
                if fresh_all or fail[blk]:
                    ssync[j] = s[j]
    return v


# ---- one configuration's bookkeeping ----------------------------------------------------------------


class Config(NamedTuple):
    bound: str
    B: int
    P: int  # periodic flush after P events; 0: none

    @property
    def name(self) -> str:
        return f"{self.bound}/B{self.B}/P{self.P or 'inf'}"


@dataclass
class Work:
    bound: float = 0.0  # per (event, block): up and dn
    check: float = 0.0
    sync_add: float = 0.0  # pending terms added on synced blocks (steps)
    sync_scan: float = 0.0
    trig_scan: float = 0.0
    trig_add: float = 0.0  # pending terms added on blocks synced by the trigger search
    trig_sync_scan: float = 0.0
    flushes: int = 0
    flush_sites: float = 0.0  # N per flush: (F + 1) N in total work
    blocks_synced_step: float = 0.0  # sum over steps of synced blocks (flushes count NB)
    blocks_synced_trig: float = 0.0
    viol: int = 0
    missed: int = 0
    site_viol: int = 0

    def total(self, F: float, scan_w: float = 1.0) -> float:
        """Site operations with an FFT = F passes and a scan pass = scan_w adds."""
        return (self.bound + self.check + self.sync_add + scan_w * self.sync_scan + self.trig_scan
                + self.trig_add + scan_w * self.trig_sync_scan + (F + scan_w) * self.flush_sites)


class Book:
    """The lazy scheme's state for one configuration (module docstring), driven by Lazy below."""

    def __init__(self, cfg: Config, dim: int, L: int, prec_u: float, S: float, bound_scale: float,
                 site_check_on: bool) -> None:
        self.cfg = cfg
        self.n, self.b, self.m = _geometry(dim, L, cfg.B)
        self.N = L**dim
        self.NB = int(np.prod(self.m))
        self.bsites = int(np.prod(self.b))
        self.exact = cfg.bound == "exact_signed"
        self.tpos, self.tneg = bound_tables(dim, L, cfg.B, cfg.bound)
        self.umin = np.zeros(self.NB)
        self.lmin = np.zeros(self.NB)
        self.up = np.zeros(self.NB)
        self.dn = np.zeros(self.NB)
        self.slack = np.zeros(self.NB)
        self.eb = np.zeros(self.NB, dtype=np.int64)
        self.fail = np.zeros(self.NB, dtype=np.bool_)
        self.u, self.S, self.lg = prec_u, S, math.log2(self.N)
        self.scale = float(bound_scale)
        self.E = 0
        self.E_flush = 0
        self.work = Work()
        self.ssync = np.zeros(self.N) if site_check_on else None
        self.F_flush = FFT_PASSES  # the flush decision's price of an FFT, in passes

    def start(self, eu: np.ndarray, el: np.ndarray, s: np.ndarray) -> None:
        apply_sync(self.fail, True, self.umin, self.lmin, self.up, self.dn, self.eb, 0, eu, el)
        if self.ssync is not None:
            self.ssync[:] = s

    def _flush_cost(self) -> float:
        return (self.F_flush + 1.0) * self.N + self.NB

    def _sync(self, nf: int, cost: int, eu, el, s, trig: bool) -> None:
        w = self.work
        periodic = (not trig) and self.cfg.P and self.E - self.E_flush >= self.cfg.P
        if periodic or cost > self._flush_cost():
            w.flushes += 1
            w.flush_sites += self.N
            w.check += self.NB
            if trig:
                w.blocks_synced_trig += self.NB
            else:
                w.blocks_synced_step += self.NB
            self.E_flush = self.E
            allb = True
        else:
            pend_terms = cost - self.bsites * nf  # cost = B^D (pending + 1) per block
            if trig:
                w.trig_add += pend_terms
                w.trig_sync_scan += self.bsites * nf
                w.blocks_synced_trig += nf
            else:
                w.sync_add += pend_terms
                w.sync_scan += self.bsites * nf
                w.blocks_synced_step += nf
            allb = False
        if self.ssync is not None:
            w.site_viol += site_check(s, self.ssync, allb, self.fail, self.eb, self.E, self.up, self.dn,
                                      self.slack, *self.n, *self.b, self.m[1], self.m[2])
        apply_sync(self.fail, allb, self.umin, self.lmin, self.up, self.dn, self.eb, self.E, eu, el)

    def step(self, sites, d, k, nxt, nnxt, gamma, eu, el, s) -> None:
        """After a step of k events (sites, d) whose field gives block extrema (eu, el); nxt[:nnxt] is the
        engine's unstable set of the next step."""
        w = self.work
        self.E += k
        bound_update(sites, d, k, self.exact, *self.n, *self.b, *self.m, self.tpos, self.tneg, self.scale,
                     self.up, self.dn)
        w.bound += 2.0 * k * self.NB
        slacks(self.up, self.dn, self.eb, self.E, self.lg, self.S, self.u, self.slack)
        nf, cost = step_check(self.umin, self.lmin, self.up, self.dn, self.slack, self.eb, self.E, gamma,
                              self.bsites, self.fail)
        w.check += self.NB
        w.viol += verify_blocks(self.umin, self.lmin, self.up, self.dn, self.slack, self.eb, self.E, eu, el,
                                1.0)
        self._sync(nf, cost, eu, el, s, trig=False)
        w.missed += missed_sites(nxt, nnxt, self.eb, self.E, *self.n[1:], *self.b, self.m[1], self.m[2])

    def trigger(self, i: int, eu, el, s) -> None:
        w = self.work
        slacks(self.up, self.dn, self.eb, self.E, self.lg, self.S, self.u, self.slack)
        nf, cost = trigger_select(self.umin, self.up, self.slack, self.eb, self.E, eu, self.bsites, self.fail)
        w.trig_scan += 2 * self.NB
        w.viol += verify_blocks(self.umin, self.lmin, self.up, self.dn, self.slack, self.eb, self.E, eu, el,
                                1.0)
        self._sync(nf, cost, eu, el, s, trig=True)
        w.missed += missed_sites(np.array([i], dtype=np.int64), 1, self.eb, self.E, *self.n[1:], *self.b,
                                 self.m[1], self.m[2])


@dataclass
class Eager:
    """The engine's own counts, seen step by step (compared with Result.counters)."""

    triggers: int = 0
    steps: int = 0
    events: int = 0
    fft_steps: int = 0
    sparse_steps: int = 0
    sparse_events: int = 0
    fft_events: int = 0

    def work(self, N: int, F: float, scan_w: float = 1.0) -> float:
        return N * (self.sparse_events + scan_w * self.sparse_steps + F * self.fft_steps)


class Lazy:
    """Every configuration's Book, fed from one exact field (the engine's, or the replay's)."""

    def __init__(self, dim: int, L: int, configs: list[Config], precision: str = "float64",
                 gamma_max: float = 2.0, bound_scale: float = 1.0, site_check_on: bool = False) -> None:
        self.dim, self.L, self.N = dim, L, L**dim
        u = U64 if precision == "float64" else U32
        self.books = [Book(c, dim, L, u, 2.0 + 2.0 * gamma_max, bound_scale, site_check_on) for c in configs]
        self.Bs = sorted({c.B for c in configs})
        self.geo = {B: _geometry(dim, L, B) for B in self.Bs}
        self.ext = {B: (np.zeros(int(np.prod(self.geo[B][2]))), np.zeros(int(np.prod(self.geo[B][2]))))
                    for B in self.Bs}
        self.eager = Eager()
        self.k_star = 0
        self.started = False

    def _extrema(self, s: np.ndarray, th: np.ndarray) -> None:
        B0 = self.Bs[0]
        n, b, m = self.geo[B0]
        fu, fl = self.ext[B0]
        block_extrema(s, th, *n, *b, m[1], m[2], fu, fl)
        for B in self.Bs[1:]:
            if B % B0:
                n2, b2, m2 = self.geo[B]
                block_extrema(s, th, *n2, *b2, m2[1], m2[2], *self.ext[B])
                continue
            _, bb, mm = self.geo[B]
            r = tuple(bi // b0i for bi, b0i in zip(bb, b, strict=True))
            coarsen(fu, fl, *m, *r, *self.ext[B])

    def start(self, s: np.ndarray, th: np.ndarray) -> None:
        self._extrema(s, th)
        for bk in self.books:
            bk.start(*self.ext[bk.cfg.B], s)
        self.started = True

    def on_trigger(self, i: int, s: np.ndarray, th: np.ndarray) -> None:
        self.eager.triggers += 1
        for bk in self.books:
            bk.trigger(i, *self.ext[bk.cfg.B], s)

    def on_step(self, sites: np.ndarray, d: np.ndarray, nxt: np.ndarray, gamma: float, s: np.ndarray,
                th: np.ndarray) -> None:
        k = sites.size
        e = self.eager
        e.steps += 1
        e.events += k
        if k > self.k_star:
            e.fft_steps += 1
            e.fft_events += k
        else:
            e.sparse_steps += 1
            e.sparse_events += k
        self._extrema(s, th)
        for bk in self.books:
            bk.step(sites, d, k, nxt, nxt.size, gamma, *self.ext[bk.cfg.B], s)


class Recording(Simulation):
    """The engine, every step in its Python loop (fast = False: bitwise the numba loop), reporting each
    trigger and step to a Lazy (and, when `stream` is a list, appending the events to it for a replay)."""

    lazy: Lazy
    stream: list | None

    def attach(self, lazy: Lazy, stream: list | None = None) -> Recording:
        self.fast = False
        self.bookkeeping = lazy
        self.stream = stream
        lazy.k_star = self.prop.k_star
        lazy.start(self.s, self.th)
        return self

    progress: Any = None  # called as progress(self) at triggers, at most every progress_s seconds
    progress_s = 120.0
    _last_progress = 0.0

    def _avalanche(self, trigger: int | None, k: int) -> None:
        if trigger is not None:
            if self.progress is not None and time.perf_counter() - self._last_progress >= self.progress_s:
                if self._last_progress:
                    self.progress(self)
                self._last_progress = time.perf_counter()
            self.bookkeeping.on_trigger(int(trigger), self.s, self.th)
            if self.stream is not None:
                self.stream.append(("t", int(trigger)))
        super()._avalanche(trigger, k)

    def _python_step(self, k: int, trigger_first: bool) -> tuple[int, float]:
        sites = self._sites[:k].copy()
        nu, x = super()._python_step(k, trigger_first)
        d = self._d[:k].copy()
        self.bookkeeping.on_step(sites, d, self._sites[:nu], self._gload, self.s, self.th)
        if self.stream is not None:
            self.stream.append(("s", sites, d))
        return nu, x


def replay(params: SampleParams, s0: np.ndarray, th0: np.ndarray, stream: list, lazy: Lazy) -> dict[str, int]:
    """Replay a recorded event stream on an eager field of its own (hpcepm's Propagator, so the same
    k_star and the same bits as the engine), finding every trigger and unstable set itself and checking
    them against the stream; feeds `lazy`. Returns the replay's own counters (standard variant: the
    thresholds never change)."""
    prop = Propagator((params.dim, params.L), 1, precision=params.precision)
    s, th = s0.copy(), th0.copy()
    prop.uniform_threshold = float(th[0]) if np.all(th == th[0]) else 0.0
    N = s.size
    unstable = np.zeros(N, dtype=np.int64)
    lazy.k_star = prop.k_star
    lazy.start(s, th)
    gamma = 0.0
    cnt = {"triggers": 0, "steps": 0, "events": 0, "fft_steps": 0, "sparse_steps": 0, "mismatch": 0}
    expect: np.ndarray | None = None  # the unstable set the replay found after its last step
    for item in stream:
        if item[0] == "t":
            if expect is not None and expect.size:
                cnt["mismatch"] += 1  # the stream triggered while the replay still had unstable sites
            i, x = prop.next_trigger(s, th, gamma)
            if i != item[1]:
                cnt["mismatch"] += 1
            lazy.on_trigger(item[1], s, th)
            gamma += x
            cnt["triggers"] += 1
            expect = np.array([item[1]], dtype=np.int64)
            continue
        _, sites, d = item
        if expect is None or not np.array_equal(expect, sites):
            cnt["mismatch"] += 1
        k = sites.size
        buf = np.array(sites, dtype=np.int64)
        nu = prop.apply_scan(s, buf, np.asarray(d, dtype=np.float64), k, th, gamma, unstable)
        expect = unstable[:nu].copy()
        cnt["steps"] += 1
        cnt["events"] += k
        cnt["fft_steps" if prop.uses_fft(k) else "sparse_steps"] += 1
        lazy.on_step(sites, d, expect, gamma, s, th)
    return cnt


# ---- one sample, the table -----------------------------------------------------------------------------


def period(text: str, N: int) -> int:
    """'N/q' -> N // q, else the integer itself (0: no periodic flush)."""
    if text.startswith("N/"):
        return max(1, N // int(text[2:]))
    return int(text)


def configs_for(dim: int, L: int, bounds: tuple[str, ...], blocks: tuple[int, ...] | None,
                periods: tuple[str, ...]) -> list[Config]:
    Bs = [B for B in (blocks or BLOCKS[dim]) if L % B == 0 and L // B >= 2]
    return [Config(b, B, period(P, L**dim)) for b in bounds for B in Bs for P in periods]


@numba.njit(cache=True)
def sync_block_2d(s, g, L, o0, o1, B, sites, d, p, th, offset):
    """Make one B x B block exact, as an implementation would: its p pending events added row by row
    (kernel rows of the event's displacement, split at the periodic wrap), then scanned; returns the
    block's minimum upper margin. The timing unit of a sync (op_costs)."""
    for m in range(p):
        x = sites[m]
        x0, x1 = x // L, x % L
        dm = d[m]
        c = o1 - x1
        if c < 0:
            c += L
        for i in range(B):
            r = o0 + i - x0
            if r < 0:
                r += L
            srow = (o0 + i) * L + o1
            grow = r * L
            n1 = min(B, L - c)
            for j in range(n1):
                s[srow + j] += dm * g[grow + c + j]
            for j in range(n1, B):
                s[srow + j] += dm * g[grow + j - n1]
    mn = np.inf
    for i in range(B):
        base = (o0 + i) * L + o1
        for j in range(B):
            mn = min(mn, th[base + j] - (s[base + j] + offset))
    return mn


@numba.njit(cache=True)
def sync_blocks_2d(s, g, L, origins, B, sites, d, p, th):
    tot = 0.0
    for q in range(origins.shape[0]):
        tot += sync_block_2d(s, g, L, origins[q, 0], origins[q, 1], B, sites, d, p, th, 0.0)
    return tot


def op_costs(L: int, B: int, reps: int = 3) -> dict[str, float]:
    """CPU nanoseconds per site operation of each kind on a 2D L lattice (process time, minimum of
    `reps`): eager (one more event of a sparse step, the engine's own kernel: Propagator.apply_sparse of
    8 sites minus 1, per site), sync (sync_block_2d of 32 pending events on random blocks, per site and
    event), scan (sync_block_2d with no event, per site), bound (bound_update exact_signed, per event and
    block, both bounds). The machine's load enters these times; their ratios are what the table uses."""
    from hpcepm.model.propagator import best_time

    N = L * L
    rng = np.random.default_rng(1)
    prop = Propagator((2, L), 1)
    s = rng.uniform(-0.5, 0.5, N)
    th = np.ones(N)
    un = np.zeros(N, dtype=np.int64)
    sites = rng.choice(N, 64, replace=False).astype(np.int64)
    d = rng.standard_normal(64) * 1e-9
    clock = time.process_time
    reps_e = max(3, int(2e7 // N))
    t8 = best_time(lambda: prop.apply_sparse(s, sites, d, 8, th, 0.0, un), reps_e, reps, clock)
    t1 = best_time(lambda: prop.apply_sparse(s, sites, d, 1, th, 0.0, un), reps_e, reps, clock)
    eager = (t8 - t1) / 7 / N
    g = make_kernel(2, L).g.reshape(-1)
    nb = L // B
    origins = (rng.integers(0, nb, size=(256, 2)) * B).astype(np.int64)
    p = 32

    def sync(pp):
        sync_blocks_2d(s, g, L, origins, B, sites, d, pp, th)

    sync(p)
    ts = best_time(lambda: sync(p), 3, reps, clock)
    t0 = best_time(lambda: sync(0), 30, reps, clock)
    # events near the block (within 2 blocks): the kernel rows they read are the hot ones near G(0)
    near = np.empty_like(sites)
    o0, o1 = int(origins[0, 0]), int(origins[0, 1])
    dx = rng.integers(-2 * B, 3 * B, size=(near.size, 2))
    near[:] = ((o0 + dx[:, 0]) % L) * L + (o1 + dx[:, 1]) % L
    one = origins[:1].repeat(256, axis=0)
    tn_ = best_time(lambda: sync_blocks_2d(s, g, L, one, B, near, d, p, th), 3, reps, clock)
    t0n = best_time(lambda: sync_blocks_2d(s, g, L, one, B, near, d, 0, th), 30, reps, clock)
    n_, b_, m_ = _geometry(2, L, B)
    tp, tn = bound_tables(2, L, B, "exact_signed")
    up, dn = np.zeros(nb * nb), np.zeros(nb * nb)
    tb = best_time(lambda: bound_update(sites, d, 64, True, *n_, *b_, *m_, tp, tn, 1.0, up, dn),
                   max(3, int(2e7 // (64 * nb * nb))), reps, clock)
    pp_, pn_ = bound_tables(2, L, B, "pair_signed")
    tbp = best_time(lambda: bound_update(sites, d, 64, False, *n_, *b_, *m_, pp_, pn_, 1.0, up, dn),
                    max(3, int(2e7 // (64 * nb * nb))), reps, clock)
    return {"eager": eager * 1e9, "sync": (ts - t0) / (256 * B * B * p) * 1e9,
            "sync_near": (tn_ - t0n) / (256 * B * B * p) * 1e9,
            "scan": t0 / (256 * B * B) * 1e9, "bound": tb / (64 * nb * nb) / 2 * 1e9,
            "bound_pair": tbp / (64 * nb * nb) / 2 * 1e9}


def unit_weights(dim: int, L: int) -> tuple[float, float]:
    """(F, scan weight) in site-add units from the packaged calibration (hpcepm/plan/calibration.json)."""
    from hpcepm.plan.calibrate import PACKAGED
    from hpcepm.plan.costmodel import CostModel

    u, _ = CostModel.load(PACKAGED).unit_times(dim, L)
    N = L**dim
    site = u["site"] / N  # seconds per site of one more kernel term
    return u["fft"] / (site * N), max(u["sparse1"] / u["site"] - 1.0, 0.0)


def run_sample(dim: int, L: int, R: float, sample: int, configs: list[Config], bound_scale: float = 1.0,
               site_check_on: bool = False, keep_stream: bool = False,
               partial: str | None = None) -> dict[str, Any]:
    """One campaign sample under the Recording engine: eager counts, every configuration's Work. With
    `partial` (a path), the table so far is written there as JSON every few minutes (long runs)."""
    p = sample_params(dim, L, R)
    seed = sample_seed(p, sample)
    lazy = Lazy(dim, L, configs, p.precision, p.gamma_max, bound_scale, site_check_on)
    sim = Recording(p, seed)
    s0, th0 = sim.s.copy(), sim.th.copy()
    stream: list | None = [] if keep_stream else None
    sim.attach(lazy, stream)
    if partial:
        def dump(s: Recording) -> None:
            row = {"dim": dim, "L": L, "R": R, "sample": sample, "lazy": lazy}
            tab = summarize([row])
            with open(partial, "w") as f:
                json.dump({"gamma": s._gload, "cpu_s": time.process_time() - t0, "rows": tab}, f)
            b = max(tab, key=lambda x: x["eager"] / x["lazy"])
            print(f"#   partial: gamma {s._gload:.4f}, events {lazy.eager.events}, best {b['config']} "
                  f"{b['eager'] / b['lazy']:.2f}", flush=True)

        sim.progress = dump
    t0 = time.process_time()
    sim.advance()
    cpu = time.process_time() - t0
    res = sim.result()
    out: dict[str, Any] = {"dim": dim, "L": L, "R": R, "sample": sample, "cpu_s": cpu, "lazy": lazy,
                           "result": res, "k_star": sim.prop.k_star, "gamma_stop": res.gamma_stop}
    if keep_stream:
        out.update(stream=stream, s0=s0, th0=th0, params=p)
    return out


def summarize(rows: list[dict[str, Any]], F: float | None = None) -> list[dict[str, Any]]:
    """Per (size, config): eager and lazy work summed over the samples, the gain, shares, checks."""
    table = []
    for r in rows:
        dim, L = r["dim"], r["L"]
        N = L**dim
        Fc, scan_w = unit_weights(dim, L)
        e = r["lazy"].eager
        for bk in r["lazy"].books:
            w = bk.work
            steps = max(e.steps, 1)
            table.append({
                "dim": dim, "L": L, "R": r["R"], "sample": r["sample"], "config": bk.cfg.name,
                "bound": bk.cfg.bound, "B": bk.cfg.B, "P": bk.cfg.P,
                "eager": e.work(N, FFT_PASSES), "lazy": w.total(FFT_PASSES),
                "eager_cal": e.work(N, Fc, scan_w), "lazy_cal": w.total(Fc, scan_w),
                "F_cal": Fc, "scan_w": scan_w,
                "frac_step": w.blocks_synced_step / steps / bk.NB,
                "frac_trig": w.blocks_synced_trig / max(e.triggers, 1) / bk.NB,
                "flushes": w.flushes, "events": e.events, "steps": e.steps, "triggers": e.triggers,
                "fft_steps": e.fft_steps,
                "parts": {"bound": w.bound, "check": w.check, "sync": w.sync_add + w.sync_scan,
                          "trigger": w.trig_scan + w.trig_add + w.trig_sync_scan,
                          "flush": (FFT_PASSES + 1) * w.flush_sites},
                "viol": w.viol, "missed": w.missed, "site_viol": w.site_viol,
                "work": dataclasses.asdict(w), "eager_counts": dataclasses.asdict(e), "NB": bk.NB,
                "bsites": bk.bsites, "k_star": r["lazy"].k_star,
            })
    return table


def _op_proxy(dim: int, L: int, B: int) -> tuple[int, int]:
    """The 2D (L, B) whose op costs stand for a (dim, L, B) lattice: itself in 2D; in 3D the 2D lattice
    and block of about the same sites (N, B^3). An approximation: 3D block rows are shorter."""
    if dim == 2:
        return L, B
    L2 = int(2 ** round(math.log2(math.sqrt(L**3))))
    B2 = min((8, 16, 32), key=lambda b: abs(math.log(b * b / B**3)))
    return L2, B2


def add_times(table: list[dict[str, Any]], costs: dict[tuple[int, int], dict[str, float]]) -> None:
    """Seconds per sample from the op counts: eager from the packaged calibration (site, sparse1, fft),
    lazy with each op's measured cost relative to the eager kernel-term add (op_costs, same machine, same
    moment): 'pess' with syncs of random pending events and the exact table's gathers, 'opt' with
    pending events near the block (hot kernel rows) and a contiguous table (the pair table's speed)."""
    from hpcepm.plan.calibrate import PACKAGED
    from hpcepm.plan.costmodel import CostModel

    cm = CostModel.load(PACKAGED)
    for row in table:
        dim, L, B = row["dim"], row["L"], row["B"]
        N = L**dim
        u, _ = cm.unit_times(dim, L)
        site_s = u["site"] / N
        scan_s = max(u["sparse1"] - u["site"], 0.0) / N
        e, w = row["eager_counts"], row["work"]
        row["eager_t"] = (N * (e["sparse_events"] * site_s + e["sparse_steps"] * scan_s)
                          + e["fft_steps"] * u["fft"])
        key = _op_proxy(dim, L, B)
        if key not in costs:
            costs[key] = op_costs(*key)
        c = costs[key]
        rel = {k: v / c["eager"] for k, v in c.items()}
        common = site_s * (w["check"] + w["trig_scan"]) + w["flushes"] * (u["fft"] + scan_s * N)
        scans = w["sync_scan"] + w["trig_sync_scan"]
        adds = w["sync_add"] + w["trig_add"]
        row["lazy_tp"] = common + site_s * (rel["bound"] * w["bound"] + rel["sync"] * adds
                                            + rel["scan"] * scans)
        row["lazy_to"] = common + site_s * (rel["bound_pair"] * w["bound"] + rel["sync_near"] * adds
                                            + rel["scan"] * scans)


def _agg(table: list[dict[str, Any]]) -> dict[tuple, dict[str, Any]]:
    """Sum work over the samples of each (dim, L, config)."""
    agg: dict[tuple, dict[str, Any]] = {}
    for t in table:
        key = (t["dim"], t["L"], t["config"])
        a = agg.setdefault(key, {**t, "n": 0, "gains": [], "eager": 0.0, "lazy": 0.0, "eager_cal": 0.0,
                                 "lazy_cal": 0.0, "frac_step_l": [], "frac_trig_l": [], "flushes": 0,
                                 "viol": 0, "missed": 0, "site_viol": 0,
                                 "parts": dict.fromkeys(t["parts"], 0.0)})
        a["n"] += 1
        a["gains"].append(t["eager"] / t["lazy"])
        if a["n"] == 1:
            for f in ("eager_t", "lazy_tp", "lazy_to"):
                if f in t:
                    a[f] = 0.0
        for f in ("eager", "lazy", "eager_cal", "lazy_cal", "flushes", "viol", "missed", "site_viol",
                  "eager_t", "lazy_tp", "lazy_to"):
            if f in t:
                a[f] += t[f]
        a["frac_step_l"].append(t["frac_step"])
        a["frac_trig_l"].append(t["frac_trig"])
        for kk, v in t["parts"].items():
            a["parts"][kk] += v
    return agg


GAINS = {"ops": ("eager", "lazy"), "t-pess": ("eager_t", "lazy_tp"), "t-opt": ("eager_t", "lazy_to")}


def print_table(table: list[dict[str, Any]], best_only: bool = False, out=sys.stdout,
                by: str = "ops") -> dict[tuple, Any]:
    """Print the aggregated table (or each size's best configuration by the gain `by`); returns the
    best per (dim, L)."""
    agg = _agg(table)
    best: dict[tuple, Any] = {}
    num, den = GAINS[by]
    for key, a in agg.items():
        size = key[:2]
        if size not in best or a[num] / a[den] > best[size][num] / best[size][den]:
            best[size] = a
    hdr = (f"{'D':>1} {'L':>5} {'R':>5} {'n':>2} {'config':<24} {'eager/lazy':>10} {'+-':>5} {'cal':>6} "
           f"{'exact/step':>10} {'exact/trig':>10} {'flush':>5}  shares bound/check/sync/trig/flush"
           f"  {'viol':>4} {'miss':>4} {'site':>4}")
    print(hdr, file=out)
    for key in sorted(agg, key=lambda k: (k[0], k[1], -agg[k]["eager"] / agg[k]["lazy"])):
        a = agg[key]
        if best_only and a is not best[key[:2]]:
            continue
        g = a["eager"] / a["lazy"]
        sd = float(np.std(a["gains"], ddof=1) / math.sqrt(a["n"])) if a["n"] > 1 else float("nan")
        sh = "/".join(f"{a['parts'][p] / a['lazy']:.2f}" for p in PARTS)
        tt = (f"  t-pess {a['eager_t'] / a['lazy_tp']:5.2f} t-opt {a['eager_t'] / a['lazy_to']:5.2f} "
              f"(eager {a['eager_t'] / a['n']:.3g} s)" if "lazy_tp" in a else "")
        print(f"{a['dim']:>1} {a['L']:>5} {a['R']:>5.2f} {a['n']:>2} {a['config']:<24} {g:>10.2f} {sd:>5.2f} "
              f"{a['eager_cal'] / a['lazy_cal']:>6.2f} {np.mean(a['frac_step_l']):>10.4f} "
              f"{np.mean(a['frac_trig_l']):>10.4f} {a['flushes']:>5}  {sh}  {a['viol']:>4} {a['missed']:>4} "
              f"{a['site_viol']:>4}{tt}", file=out)
    return best


def project(best: dict[tuple, Any], dim: int, target: int, out=sys.stdout, by: str = "ops",
            min_L: int = 0) -> dict[str, Any] | None:
    """Weighted least-squares fit of ln(gain) = a + alpha ln L over the measured sizes L >= min_L of
    `dim` (each size's best configuration by `by`), projected to L = target; weights from the per-size
    sample spread of the op gain (0.1 in ln for a single sample), widened by the fit's chi^2 / dof."""
    pts = sorted((k[1], v) for k, v in best.items() if k[0] == dim and k[1] >= min_L)
    if len(pts) < 2:
        return None
    num, den = GAINS[by]
    Ls = np.array([p[0] for p in pts], dtype=float)
    g = np.array([p[1][num] / p[1][den] for p in pts])
    se = np.array([np.std(np.log(p[1]["gains"]), ddof=1) / math.sqrt(len(p[1]["gains"]))
                   if len(p[1]["gains"]) > 1 else 0.1 for p in pts])
    se = np.maximum(se, 0.02)
    X = np.stack([np.ones_like(Ls), np.log(Ls)], axis=1)
    W = np.diag(1.0 / se**2)
    cov = np.linalg.inv(X.T @ W @ X)
    coef = cov @ X.T @ W @ np.log(g)
    resid = np.log(g) - X @ coef
    dof = len(Ls) - 2
    chi2 = float(resid @ W @ resid)
    if dof > 0 and chi2 / dof > 1:
        cov = cov * (chi2 / dof)  # the points scatter more than their sample errors: widen
    x = np.array([1.0, math.log(target)])
    lg = float(x @ coef)
    lse = float(math.sqrt(x @ cov @ x))
    last = float(math.log(g[-1] / g[-2]) / math.log(Ls[-1] / Ls[-2]))
    res = {"dim": dim, "target": target, "alpha": float(coef[1]), "alpha_se": float(math.sqrt(cov[1, 1])),
           "gain": math.exp(lg), "lo": math.exp(lg - lse), "hi": math.exp(lg + lse), "last_slope": last,
           "gain_last_slope": float(g[-1] * (target / Ls[-1]) ** last), "sizes": Ls.tolist(),
           "gains": g.tolist()}
    print(f"D={dim} [{by}]: gain ~ L^{res['alpha']:.2f}+-{res['alpha_se']:.2f} over L = "
          f"{', '.join(str(int(v)) for v in Ls)} (gains {', '.join(f'{v:.2f}' for v in g)}); projected at "
          f"L = {target}: {res['gain']:.1f} (1 sigma {res['lo']:.1f} .. {res['hi']:.1f}); with the last "
          f"doubling's slope {last:.2f}: {res['gain_last_slope']:.1f}", file=out)
    return res


def report(table: list[dict[str, Any]], timed: bool = False, out=sys.stdout) -> list[dict[str, Any]]:
    """The tables, each size's best configuration (by ops, and by time when `timed`), the projections."""
    if timed:
        costs: dict[tuple[int, int], dict[str, float]] = {}
        add_times(table, costs)
        for (L, B), c in sorted(costs.items()):
            rel = "  ".join(f"{k} {v / c['eager']:.1f}" for k, v in c.items() if k != "eager")
            print(f"op costs 2D L={L} B={B} (ns per op, eager {c['eager']:.3f}); relative: {rel}", file=out)
    print(f"\nwork in site operations (FFT = {FFT_PASSES:g} passes; 'cal': F and the scan weight of the "
          f"packaged calibration), summed over samples; +-: SE of the per-sample gain", file=out)
    best = print_table(table, out=out)
    proj = []
    for by in ("ops", "t-pess", "t-opt") if timed else ("ops",):
        print(f"\nbest configuration per size by {by}:", file=out)
        b = print_table(table, best_only=True, out=out, by=by)
        print(file=out)
        for dim, target in ((2, 4096), (3, 164)):
            for lo in (0, 256 if dim == 2 else 32):
                pr = project(b, dim, target, out=out, by=by, min_L=lo)
                if pr:
                    pr["by"], pr["min_L"] = by, lo
                    proj.append(pr)
    del best
    return proj


def _sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        d, L = part.split(":")
        out.append((int(d), int(L)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2D L 64, 128 and 3D L 16, one sample (seconds)")
    ap.add_argument("--sizes", default="2:512,2:1024,3:48", help="dim:L,... (default 2:512,2:1024,3:48)")
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--first-sample", type=int, default=0)
    ap.add_argument("--R", type=float, default=None, help="override R (default: the paper's R_c(L) fit)")
    ap.add_argument("--bounds", default=",".join(BOUNDS))
    ap.add_argument("--blocks", default=None, help="block sides, e.g. 8,16,32 (default per dim)")
    ap.add_argument("--periods", default=",".join(str(p) for p in PERIODS))
    ap.add_argument("--configs", default=None, metavar="BOUND:B:P,...",
                    help="explicit configurations instead of bounds x blocks x periods, e.g. "
                         "exact_signed:8:N/1024,exact_signed:16:0")
    ap.add_argument("--bound-scale", type=float, default=1.0, help="plant a bug: bounds times this")
    ap.add_argument("--site-check", action="store_true", help="also check every deferred site")
    ap.add_argument("--json", default=None, help="also write every row as JSON")
    ap.add_argument("--report", nargs="+", default=None, metavar="JSON",
                    help="only print the tables of earlier runs' --json files, merged")
    ap.add_argument("--timed", action="store_true",
                    help="also time each op kind here (op_costs) and give the gain in seconds")
    ap.add_argument("--op-costs", default=None, metavar="L:B,...",
                    help="only time one site operation of each kind (2D), e.g. 1024:8,2048:16")
    a = ap.parse_args(argv)
    if a.op_costs:
        for part in a.op_costs.split(","):
            L, B = (int(v) for v in part.split(":"))
            c = op_costs(L, B)
            rel = "  ".join(f"{k} {v / c['eager']:.1f}" for k, v in c.items() if k != "eager")
            print(f"2D L={L} B={B}: ns per site op: " + "  ".join(f"{k} {v:.3f}" for k, v in c.items())
                  + "   / eager: " + rel, flush=True)
        return 0
    if a.report:
        table = []
        for path in a.report:
            with open(path) as f:
                table += json.load(f)["rows"]
        report(table, a.timed)
        return 0
    sizes = list(QUICK) if a.quick else _sizes(a.sizes)
    samples = 1 if a.quick else a.samples
    bounds = tuple(a.bounds.split(","))
    blocks = tuple(int(b) for b in a.blocks.split(",")) if a.blocks else None
    periods = tuple(a.periods.split(","))
    rows = []
    for dim, L in sizes:
        R = a.R if a.R is not None else default_R(dim, L)
        for smp in range(a.first_sample, a.first_sample + samples):
            cfgs = configs_for(dim, L, bounds, blocks, periods)
            if a.configs:
                cfgs = [Config(b, int(B), period(P, L**dim))
                        for b, B, P in (c.split(":", 2) for c in a.configs.split(","))]
            part = f"{a.json}.D{dim}L{L}s{smp}.partial" if a.json else None
            r = run_sample(dim, L, R, smp, cfgs, a.bound_scale, a.site_check or a.quick, partial=part)
            c = r["result"].counters
            e = r["lazy"].eager
            same = (c["triggers"], c["steps"], c["events"]) == (e.triggers, e.steps, e.events)
            print(f"# D={dim} L={L} R={R} sample {smp}: {r['cpu_s']:.1f} s CPU (instrumented), triggers "
                  f"{c['triggers']} steps {c['steps']} (fft {c['fft_steps']}) events {c['events']}, k_star "
                  f"{r['k_star']}, gamma_stop {r['gamma_stop']:.4f}, dn_max {r['result'].dn_max:.4f}; "
                  f"counters seen = engine's: {same}", flush=True)
            rows.append(r)
    table = summarize(rows)
    proj = report(table, a.timed)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": table, "projection": proj}, f, indent=1)
    bad = sum(t["viol"] + t["missed"] + t["site_viol"] for t in table)
    if bad and a.bound_scale == 1.0:
        print(f"VERIFICATION FAILED: {bad} violations", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
