"""The recorder of one AQS run: grid curves, maxima, counters, optional snapshots and avalanche list.

Work per avalanche step is O(k) (k yielding sites); O(N) work happens only when a grid point or a
snapshot is recorded, and at the end (residuals).

Lines: family a (axis a = 0..D-1) has L lines, line c = the L^(D-1) sites with coordinate a equal to c
(2D: rows x = c and columns y = c; 3D: x-, y- and z-planes). line_counts[a * L + c] = how many distinct
sites of that line have yielded at least once since the end of the preparation ("n from loading" below),
and

    n = max over a, c of line_counts[a L + c] / L^(D-1).

Grid (sample.py): sigma(gamma_k) = mean(s) + gamma_k (mean accumulated in float64) with the state after
every avalanche triggered at a strain <= gamma_k (sigma_j = s_j + gamma between triggers, slope mu = 1);
n(gamma_k) likewise.
Avalanche: Delta_sigma = (sum of its increments) / N; Delta_n = n after - n before. The maxima keep the
first avalanche attaining them; with no avalanche at all they stay NaN. The maxima are over AQS steps
(a trigger and its avalanche) only:

    initial relaxation  an initially unstable state (random_thresholds with M < 1: the sites with
                        |sigma| > threshold) relaxes at strain 0 without a trigger. It is the end of the
                        preparation, not an AQS step: its jumps are recorded apart, as dn_initial and
                        dsig_initial (0 when the start is stable), its yields count in the counters, and
                        it is left out of the maxima and of the avalanche list.
    n from loading      the marks "yielded at least once" (counts, line_counts, nmax) are reset when the
                        initial relaxation ends, so n counts the yields of AQS steps only:

                            n(gamma) = max over lines of (sites of the line yielded in an AQS step at a
                                       strain <= gamma) / L^(D-1),   n = 0 before the first trigger,
                            dn_initial = n of the preparation alone (it starts from 0)

                        and a snapshot's per-site counts are the events of AQS steps only, so n at a
                        snapshot strain is the line fill of (snapshot counts > 0). Applied to every
                        relaxation at strain 0 (any variant, a state given by hand); a stable start
                        (standard, force_balanced_copula) has none, so nothing changes there.

Why (docs/MODEL.md): at M = 0.8 the relaxation at gamma = 0 was the largest jump of n in 88% of the samples
at L = 64 and in all of them at L = 128, so Delta n_max measured the preparation, not the yielding, and
<Delta n_max> at M = 0.7 exceeded the brittle M = 1.2. Left out of the maxima but kept in n, the
preparation's yields still filled lines before loading began and lowered every later jump of n on them
(the paper's random-threshold model is a prepare-then-load protocol, Popovic et al. 2018): hence the
reset. Not stored: the preparation's per-site marks (N values), so n with the preparation counted is not
recoverable from a result; benchmarks/rt_preparation.py measures the difference.

Invariants at the end (sample.Result):
    residual_mean_stress = |mean(s_end) - (mean(s_0) - sum(d) / N)|          (the offset gamma cancels)
    residual_line_means  = max - min over the lines of families 0 and 1 of (line mean now - at start)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numba
import numpy as np

from .records import wire
from .sample import AVALANCHE_DTYPE, COUNTERS, SampleParams


class YieldArrays(NamedTuple):
    """The recorder's arrays that count_yields updates, as one record read by field name in numba
    (Recorder.yield_arrays()): counts (int32, N) per-site events, line_counts (int64, D L) first yields per
    line, mark (int64, N, or 1 when not track) the avalanche each site last yielded in, on a dim-D lattice
    of side L."""

    counts: np.ndarray
    line_counts: np.ndarray
    mark: np.ndarray
    dim: int
    L: int
    track: bool


@numba.njit(cache=True)
def count_yields(sites, k, counts, line_counts, dim, L, nmax, mark, aval_id, track):
    """Count the yields of sites[:k]: per-site events, first-yield line counts, the running max line count
    nmax, and (track) the sites not yet seen in avalanche aval_id. Returns (nmax, new distinct sites)."""
    new = 0
    for m in range(k):
        j = sites[m]
        c = counts[j]
        counts[j] = c + 1
        if c == 0:
            if dim == 2:
                x = j // L
                y = j - x * L
                a = line_counts[x] + 1
                line_counts[x] = a
                b = line_counts[L + y] + 1
                line_counts[L + y] = b
                nmax = max(nmax, a, b)
            else:
                x = j // (L * L)
                r = j - x * L * L
                y = r // L
                z = r - y * L
                a = line_counts[x] + 1
                line_counts[x] = a
                b = line_counts[L + y] + 1
                line_counts[L + y] = b
                e = line_counts[2 * L + z] + 1
                line_counts[2 * L + z] = e
                nmax = max(nmax, a, b, e)
        if track and mark[j] != aval_id:
            mark[j] = aval_id
            new += 1
    return nmax, new


@numba.njit(cache=True)
def count_yields_in(sites, k, rec, nmax, aval_id):
    """count_yields on the arrays of the YieldArrays record rec (what numba callers use)."""
    return count_yields(sites, k, rec.counts, rec.line_counts, rec.dim, rec.L, nmax, rec.mark, aval_id,
                        rec.track)


def field_mean(s: np.ndarray) -> float:
    """mean(s), accumulated in float64 whatever the field's precision."""
    return float(s.mean(dtype=np.float64))


def invariant_line_means(s: np.ndarray, dim: int, L: int) -> np.ndarray:
    """Means of the lines of families 0 and 1 (2D rows and columns, 3D x- and y-planes), concatenated;
    accumulated in float64."""
    a = s.reshape((L,) * dim)
    return np.concatenate([a.mean(axis=tuple(b for b in range(dim) if b != ax), dtype=np.float64)
                           for ax in (0, 1)])


class Recorder:
    """Everything a run records besides the fields themselves (module docstring)."""

    # (attribute, dtype) of the arrays and scalars that make the recorder's saved state
    _ARRAYS = ("counts", "line_counts", "sig_grid", "n_grid", "snap_counts", "mark")
    _SCALARS = ("nmax", "kgrid", "ksnap", "aval_id", "dsig_max", "gamma_at_dsig_max", "dn_max",
                "gamma_at_dn_max", "dn_initial", "dsig_initial")
    # Saved by this version on; a state saved before lacks them (and had no relaxation apart): 0.
    _SCALAR_DEFAULTS = {"dn_initial": 0.0, "dsig_initial": 0.0}
    # Counters appended to sample.COUNTERS later: an older state saved fewer; these then read as this
    # value (-1: unknown, the operations before the save were not counted; the engine keeps it -1).
    _COUNTER_DEFAULTS = {"sparse_events": -1}

    def __init__(self, params: SampleParams) -> None:
        self.params = params
        self.dim, self.L, self.N = params.dim, params.L, params.N
        self.per_line = params.L ** (params.dim - 1)
        self.grid = params.grid
        self.snap_gamma = np.array(params.snapshots, dtype=np.float64)
        self.track = bool(params.avalanches)
        self.counts = np.zeros(self.N, dtype=np.int32)
        self.line_counts = np.zeros(self.dim * self.L, dtype=np.int64)
        self.nmax = 0
        self.sig_grid = np.full(self.grid.size, np.nan)
        self.n_grid = np.full(self.grid.size, np.nan)
        self.kgrid = 0
        self.snap_counts = np.zeros((self.snap_gamma.size, self.N), dtype=np.int32)
        self.ksnap = 0
        self.mark = np.zeros(self.N if self.track else 1, dtype=np.int64)
        self.aval_id = 0
        self.avalanches: list[tuple[float, int, int, float, float]] = []
        self.dsig_max = self.gamma_at_dsig_max = math.nan
        self.dn_max = self.gamma_at_dn_max = math.nan
        self.dn_initial = self.dsig_initial = 0.0
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.yields_wire = wire(self.yield_arrays())  # records.py: what numba's count_yields_in is handed

    @property
    def n(self) -> float:
        return self.nmax / self.per_line

    @property
    def jmax(self) -> int:
        """Delta n_max in sites of a line (dn_max = jmax / per_line, exactly: jmax <= per_line < 2^53),
        -1 before the first AQS step."""
        return -1 if math.isnan(self.dn_max) else int(round(self.dn_max * self.per_line))

    def record_before(self, g_next: float, s: np.ndarray, mean_of: Callable[[], float] | None = None) -> None:
        """Record every grid point and snapshot at a strain < g_next: the next trigger happens at g_next,
        so their values are final. `s` is the offset-free field (sigma = s + gamma); mean_of, when given,
        returns its mean instead of field_mean(s) (the lazy path, whose s is not exact everywhere)."""
        k = self.kgrid
        if k < self.grid.size and self.grid[k] < g_next:
            mean = field_mean(s) if mean_of is None else mean_of()
            n = self.n
            while k < self.grid.size and self.grid[k] < g_next:
                self.sig_grid[k] = mean + self.grid[k]
                self.n_grid[k] = n
                k += 1
            self.kgrid = k
        while self.ksnap < self.snap_gamma.size and self.snap_gamma[self.ksnap] < g_next:
            self.snap_counts[self.ksnap] = self.counts
            self.ksnap += 1

    def begin_avalanche(self) -> int:
        """Start an avalanche; returns nmax before it."""
        self.aval_id += 1
        return self.nmax

    def yield_arrays(self) -> YieldArrays:
        """The arrays count_yields updates, as its record (the arrays themselves: updates land here)."""
        return YieldArrays(counts=self.counts, line_counts=self.line_counts, mark=self.mark,
                           dim=int(self.dim), L=int(self.L), track=bool(self.track))

    def yields(self, sites: np.ndarray, k: int) -> int:
        """Count one step's yields (O(k)); returns how many sites are new to the current avalanche."""
        self.nmax, new = count_yields(sites, k, self.counts, self.line_counts, self.dim, self.L, self.nmax,
                                      self.mark, self.aval_id, self.track)
        return new

    def end_avalanche(self, gamma: float, events: int, sites: int, dsum: float, nmax_before: int,
                      initial: bool = False) -> None:
        """Close an avalanche; `initial`: the relaxation of the initial state (module docstring)."""
        dsig = dsum / self.N
        dn = (self.nmax - nmax_before) / self.per_line
        if initial:
            self.dn_initial, self.dsig_initial = dn, dsig
            self.reset_marks()
            return
        if not dsig <= self.dsig_max:  # NaN-aware: the first avalanche sets it, later ones must exceed it
            self.dsig_max, self.gamma_at_dsig_max = dsig, gamma
        if not dn <= self.dn_max:
            self.dn_max, self.gamma_at_dn_max = dn, gamma
        if self.track:
            self.avalanches.append((gamma, events, sites, dsig, dn))

    def reset_marks(self) -> None:
        """Forget which sites have yielded (the end of the preparation, module docstring): n restarts
        from 0. The avalanche marks (mark, aval_id) stay: aval_id only grows, so no old mark can match."""
        self.counts[:] = 0
        self.line_counts[:] = 0
        self.nmax = 0

    def avalanche_array(self) -> np.ndarray:
        return np.array(self.avalanches, dtype=AVALANCHE_DTYPE)

    # ---- saved state -----------------------------------------------------------------------------------
    def get_state(self) -> dict[str, np.ndarray]:
        out = {f"rec_{a}": getattr(self, a).copy() for a in self._ARRAYS}
        out.update({f"rec_{a}": np.array(getattr(self, a)) for a in self._SCALARS})
        out["rec_avalanches"] = self.avalanche_array()
        out["rec_counters"] = np.array([self.counters[c] for c in COUNTERS], dtype=np.int64)
        return out

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        for a in self._ARRAYS:
            cur = getattr(self, a)
            new = np.asarray(state[f"rec_{a}"])
            if new.shape != cur.shape or new.dtype != cur.dtype:
                raise ValueError(f"state entry rec_{a} has shape {new.shape} / {new.dtype}, expected "
                                 f"{cur.shape} / {cur.dtype}")
            setattr(self, a, new.copy())
        for a in self._SCALARS:
            key = f"rec_{a}"
            if key not in state and a in self._SCALAR_DEFAULTS:
                setattr(self, a, self._SCALAR_DEFAULTS[a])
                continue
            v = np.asarray(state[key]).item()
            setattr(self, a, int(v) if a in ("nmax", "kgrid", "ksnap", "aval_id") else float(v))
        av = np.asarray(state["rec_avalanches"])
        self.avalanches = [tuple(r.item()) for r in av]
        saved = np.asarray(state["rec_counters"]).tolist()
        missing = COUNTERS[len(saved):]
        if len(saved) > len(COUNTERS) or any(c not in self._COUNTER_DEFAULTS for c in missing):
            raise ValueError(f"state entry rec_counters has {len(saved)} values, expected {len(COUNTERS)}")
        self.counters = {c: int(v) for c, v in zip(COUNTERS, saved, strict=False)}  # checked above
        self.counters.update({c: self._COUNTER_DEFAULTS[c] for c in missing})
        self.yields_wire = wire(self.yield_arrays())
