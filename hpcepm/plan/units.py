"""Unit costs of the engine's operations on one lattice shape, and their slow-down when a node is full.

Measured with the engine's own propagator (hpcepm.model.propagator.Propagator, public methods only), so
a faster or multi-threaded engine is absorbed by measuring again (`--calibrate-here`):

    trigger   next_trigger(s, th, offset): margins and their argmin, one per AQS trigger
    sparse1   a sparse step of one yielding site: one shifted kernel add fused with the stability scan,
              timed inside a numba loop as the engine runs its sparse steps (no Python call per step),
              on random sites (a pool of 64 sets), so that the kernel rows it reads come from all over
              the kernel and its plane table, as in a run
    site      (sparse step of 8 sites - of 1 site) / 7: each further site of a sparse step
    fft       apply_fft of k_star + 1 sites with the scan: one FFT step (FFTW threads = `threads`)

Each is the minimum over `repeats` timings of a loop of at least `work` site updates, in CPU time of the
process (wall time for an FFT with several threads), and the table keeps the minimum over several passes
over all lattices (measure_table), so that load from other processes inflates nothing systematically; the
engine's task times (cpu_s) are CPU times too.

Memory bandwidth: a worker streams a few arrays of N doubles per operation. Once these exceed the
caches, P workers on one node share the memory bandwidth and each one slows down. `slowdown` runs the
trigger and site operations in `procs` processes at once (each with its own arrays) and divides their
time by the time of one process alone:

    factor(D, L) = t(trigger + sparse1; procs processes at once) / t(trigger + sparse1; 1 process)

(median CPU time per pair over a few seconds of back-to-back loops: memory stalls count as CPU time,
time-slicing with other processes does not)

measured at shapes whose arrays exceed the cache (and below, where it is ~1). The cost model applies
it to every N-proportional term, interpolated in ln N between measured shapes, and in the number of
busy cores between 1 and `procs` (module costmodel).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence

import numba
import numpy as np

from ..model.propagator import best_time
from ..model.records import wire
from ..model.sparse import SparseContext, sparse_apply_scan
from ..model.workers import use_threads

UNIT_NAMES = ("trigger", "sparse1", "site", "fft")


def _best(fn: Callable[[], object], reps: int, repeats: int,
          clock: Callable[[], float] = time.process_time) -> float:
    return best_time(fn, reps, repeats, clock)  # CPU time by default: the cost model's unit


POOL = 64  # site sets cycled through: the steps' kernel rows come from all over the kernel (or its plane
# table), as in a run, instead of staying in the cache as they would for one fixed site


@numba.njit(cache=True)
def _sparse_loop(reps, s, ctx_w, pool, k, d, th, unstable):
    """reps sparse steps of k sites with the fused scan, inside numba as the engine runs them. ctx_w is
    records.wire(Propagator.sparse_context()), rebuilt into the record the engine's kernel reads by field
    name, so the timer cannot drift from the kernel's arguments (another record does not compile here).
    Cached on disk (numba 0.68): reloaded from the cache it needs numba's thread pool started first, which
    the Propagator does (model.workers.start_pool; tests/test_records.py reloads it in fresh processes)."""
    ctx = SparseContext(*ctx_w)
    nu = 0
    for r in range(reps):
        nu += sparse_apply_scan(s, ctx, pool[r % pool.shape[0]], d, k, th, 0.0, unstable, True)
    return nu


class Bench:
    """The arrays and propagator of one (dim, L, threads) lattice, and timers of its operations."""

    def __init__(self, dim: int, L: int, threads: int = 1) -> None:
        from ..model.kernel import make_kernel
        from ..model.propagator import Propagator

        kern = make_kernel(dim, L)
        self.prop = Propagator(kern, threads)
        self.N = N = kern.N
        rng = np.random.default_rng(12345)
        self.s = rng.uniform(-0.5, 0.5, N)
        self.th = np.full(N, 1e9)  # nothing becomes unstable: the scan lists no site
        self.margin = np.zeros(N)
        self.unstable = np.zeros(N, dtype=np.int64)
        self.pool = np.ascontiguousarray(rng.integers(0, N, size=(POOL, 8)), dtype=np.int64)
        self.d = rng.standard_normal(8) * 1e-12  # tiny increments: s stays well inside its range
        k = min(N, self.prop.k_star + 1)
        self.k_fft = k
        self.fsites = rng.choice(N, size=k, replace=False).astype(np.int64)
        self.fd = rng.standard_normal(k) * 1e-12

    def trigger(self) -> None:
        self.prop.next_trigger(self.s, self.th, 0.0)

    def sparse(self, k: int, reps: int = 1) -> int:
        """reps sparse steps of k sites of the pool (8 at most: the scratch of sparse_context holds k_star),
        the r-th on pool set r mod POOL; returns the scan's count of unstable sites summed over them."""
        if self.prop.parallel:
            use_threads(self.prop.threads)
        return int(_sparse_loop(reps, self.s, wire(self.prop.sparse_context()), self.pool, k, self.d, self.th,
                                self.unstable))

    def fft(self) -> None:
        self.prop.apply_fft(self.s, self.fsites, self.fd, self.k_fft, self.th, 0.0, self.unstable)


def measure_units(
    dim: int, L: int, threads: int = 1, work: float = 2e7, repeats: int = 5
) -> dict[str, float]:
    """Seconds per operation (module docstring) on the (dim, L) lattice with `threads` FFTW threads."""
    b = Bench(dim, L, threads)
    N = b.N
    reps = max(3, int(work // N))
    # sparse steps: `reps` of them in one call (inside numba), so that no Python call is timed
    t1 = _best(lambda: b.sparse(1, reps), 1, repeats) / reps
    r8 = max(3, reps // 8)
    t8 = _best(lambda: b.sparse(8, r8), 1, repeats) / r8
    reps_f = max(2, int(work // (N * max(1.0, math.log2(N)))))
    # FFTW threads: the wall time of a step is what a worker waits for; one thread: its CPU time,
    # which other processes on a shared machine do not inflate (memory stalls still count).
    fft_clock = time.perf_counter if threads > 1 else time.process_time
    return {
        "trigger": _best(b.trigger, reps, repeats),
        "sparse1": t1,
        "site": max((t8 - t1) / 7.0, 0.05 * t1),
        "fft": _best(b.fft, reps_f, repeats, fft_clock),
    }


def measure_table(
    shapes: Sequence[tuple[int, int]],
    threads: int = 1,
    work: float = 2e7,
    passes: int = 3,
    log: Callable[[str], None] | None = None,
) -> dict[str, dict[str, list[float]]]:
    """{str(dim): {"L": [...], unit: [...]}} for every shape, in increasing L: the minimum over `passes`
    passes over all shapes, minutes apart, so that a burst of load from other processes during one
    measurement (it can inflate a unit time by half on a shared machine) does not stay in the table."""
    best: dict[tuple[int, int], dict[str, float]] = {}
    for k in range(passes):
        for dim, L in sorted(shapes):
            u = measure_units(dim, L, threads, work)
            old = best.get((dim, L))
            best[(dim, L)] = u if old is None else {n: min(u[n], old[n]) for n in UNIT_NAMES}
            if log:
                log(
                    f"units pass {k + 1}/{passes} D={dim} L={L} threads={threads}: "
                    + ", ".join(f"{n} {u[n]:.3g} s" for n in UNIT_NAMES)
                )
    table: dict[str, dict[str, list[float]]] = {}
    for (dim, L), u in sorted(best.items()):
        t = table.setdefault(str(dim), {"L": [], **{n: [] for n in UNIT_NAMES}})
        t["L"].append(L)
        for n in UNIT_NAMES:
            t[n].append(u[n])
    return table


def _stream_probe(dim: int, L: int, seconds: float, barrier) -> float:
    """Median seconds per (trigger + one-site sparse step) on (dim, L), over about `seconds` of
    back-to-back timings started after `barrier` (all processes stream at the same time)."""
    b = Bench(dim, L, 1)
    b.trigger()
    b.sparse(1)
    reps = max(1, int(2e6 // b.N))
    if barrier is not None:
        barrier.wait()
    times = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(times) < 3:
        t0 = time.process_time()
        for _ in range(reps):
            b.trigger()
            b.sparse(1)
        times.append((time.process_time() - t0) / reps)
    return float(np.median(times))


def slowdown(
    shapes: Sequence[tuple[int, int]],
    procs: int | None = None,
    seconds: float = 3.0,
    rounds: int = 5,
    log: Callable[[str], None] | None = None,
) -> dict[str, object]:
    """{"procs": P, str(dim): {"L": [...], "factor": [...], ...}}: t(P processes at once) / t(one alone),
    the median over `rounds` alternating measurements (other load on the machine comes and goes; with 3
    rounds of 2 s the factor of one shape varied 1.0 .. 1.9 between calibrations here)."""
    import multiprocessing as mp

    procs = procs or os.cpu_count() or 1
    ctx = mp.get_context("spawn")
    out: dict[str, object] = {"procs": int(procs), "rounds": rounds, "seconds": seconds}
    with ctx.Pool(procs) as pool, ctx.Manager() as mgr:
        for dim, L in sorted(shapes):
            singles, busies = [], []
            for _ in range(rounds):
                singles.append(pool.apply(_stream_probe, (dim, L, seconds, None)))
                if procs > 1:
                    barrier = mgr.Barrier(procs)
                    busies.append(max(pool.starmap(_stream_probe, [(dim, L, seconds, barrier)] * procs)))
                else:
                    busies.append(singles[-1])
            single, busy = float(np.median(singles)), float(np.median(busies))
            factor = max(1.0, float(np.median([b / s for b, s in zip(busies, singles, strict=True)])))
            t = out.setdefault(str(dim), {"L": [], "factor": [], "single_s": [], "busy_s": []})
            assert isinstance(t, dict)
            t["L"].append(L)
            t["factor"].append(factor)
            t["single_s"].append(single)
            t["busy_s"].append(busy)
            if log:
                log(
                    f"slowdown D={dim} L={L}: 1 process {single:.3g} s, {procs} at once {busy:.3g} s per "
                    f"trigger + sparse step: x{factor:.2f} (median of {rounds})"
                )
    return out


def interp_loglog(x: float, xs: Sequence[float], ys: Sequence[float]) -> float:
    """log-log linear interpolation of y(x); outside [xs[0], xs[-1]] the end segment's power law."""
    lx = np.log(np.asarray(xs, dtype=float))
    ly = np.log(np.asarray(ys, dtype=float))
    if lx.size == 1:
        return float(ys[0])
    t = math.log(x)
    i = int(np.clip(np.searchsorted(lx, t) - 1, 0, lx.size - 2))
    slope = (ly[i + 1] - ly[i]) / (lx[i + 1] - lx[i])
    return float(math.exp(ly[i] + slope * (t - lx[i])))


def interp_lin_logx(x: float, xs: Sequence[float], ys: Sequence[float]) -> float:
    """Linear interpolation of y in ln x, clamped to the end values outside the measured range."""
    return float(np.interp(math.log(x), np.log(np.asarray(xs, dtype=float)), np.asarray(ys, dtype=float)))
