"""The machine terms of the cost model: seconds per sample from the operation counts and unit times.

For one (D, L) the machine model is

    t = lam * slow * (u_trigger T + u_sparse1 S + u_site (E_sparse - S) + u_fft F) + tau_T T

with T triggers, S sparse steps, E_sparse sparse events and F FFT steps per sample (the counts, counts.py),
the unit times u of the lattice (units.py), slow the memory-bandwidth slow-down of busy workers, and two
fitted machine terms: lam (how this machine's engine relates to its micro-benchmarks) and tau_T (the
per-trigger overhead beyond them), both >= 0. `fit_machine` fits them to engine runs at the largest
calibrated L; `machine_factor` / `scale_machine` put one factor on both from timings of another kind
(result files of another machine, stopped runs). costmodel.CostModel holds one MachineFit per D (and per
stop rule) and predicts with `m_pred`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .counts import Point

# Point.source of engine runs: "engine" (the machine fit's), "engine:<tag>" (timed in another session,
# e.g. the stopped runs and their full references of --stops-only: they enter the counts, not that fit),
# COUNTS_ONLY (runs of large lattices on their default engine path, measure.count_points: their counts
# are those of any machine and path, so they enter the counts fits only, never a time fit)
ENGINE = "engine"
COUNTS_ONLY = "engine-counts"

MIN_FIT_N, MIN_FIT_T = 4096, 0.005  # points of the machine fit (timer noise, start-up below)


@dataclass
class MachineFit:
    lam: float = 1.0
    tau_T: float = 0.0
    rel_rms: float = 0.1
    k_extrap: float = 0.05
    N_top: float = 0.0
    n_points: int = 0
    source: str = ""

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> MachineFit:
        conv = {"source": str, "n_points": int}
        names = set(cls.__dataclass_fields__)
        return cls(**{k: conv.get(k, float)(v) for k, v in d.items() if k in names})


def _nnls_small(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """min ||A x - b|| with x >= 0, by trying every active set (a handful of columns)."""
    n = A.shape[1]
    best, best_r = np.zeros(n), float(np.sum(b**2))
    for k in range(1, n + 1):
        for cols in itertools.combinations(range(n), k):
            x, *_ = np.linalg.lstsq(A[:, cols], b, rcond=None)
            if np.all(x >= 0):
                full = np.zeros(n)
                full[list(cols)] = x
                r = float(np.sum((A @ full - b) ** 2))
                if r < best_r:
                    best, best_r = full, r
    return best


def _design(c: dict[str, float], u: dict[str, float]) -> tuple[dict[str, float], float]:
    """({term: seconds of the units' part}, triggers) for mean counts c (sparse_events required)."""
    parts = {
        "triggers": u["trigger"] * c["triggers"],
        "sparse_steps": u["sparse1"] * c["sparse_steps"],
        "sparse_events": u["site"] * max(c["sparse_events"] - c["sparse_steps"], 0.0),
        "fft_steps": u["fft"] * c["fft_steps"],
    }
    return parts, c["triggers"]


def m_pred(m: MachineFit, c: dict[str, float], u: dict[str, float], slow: float = 1.0) -> float:
    """Seconds per sample of the machine model at mean counts c."""
    parts, T = _design(c, u)
    return m.lam * slow * sum(parts.values()) + m.tau_T * T


def _fit_machine_once(pts: list[Point], units_of, counts_of) -> MachineFit:
    """lam, tau_T >= 0 minimizing the relative residuals over pts."""
    rows = []
    for p in pts:
        parts, T = _design(counts_of(p), units_of(p))
        rows.append([sum(parts.values()) / p.t, T / p.t])
    lam, tau = _nnls_small(np.array(rows), np.ones(len(pts)))
    m = MachineFit(float(lam), float(tau))
    res = [m_pred(m, counts_of(p), units_of(p)) / p.t - 1.0 for p in pts]
    m.rel_rms = math.sqrt(float(np.mean(np.square(res))))
    m.n_points = len(pts)
    m.N_top = float(max(p.N for p in pts))
    return m


def fit_machine(pts: list[Point], units_of, counts_of) -> MachineFit:
    """lam, tau_T on the points of the largest calibrated L (N >= MIN_FIT_N, t >= MIN_FIT_T; every R and
    strain there): a local fit at the size whose cache regime is nearest to the larger ones the plan
    extrapolates to (smaller lattices keep more of a run in cache than their micro-benchmarks do, so a fit
    over all L, or a per-trigger overhead fitted on all L, predicts the larger ones 15-35 % too high here).
    tau_T then also absorbs what grows with the trigger count at that L. The extrapolation term is measured
    the same way: the fit at the next smaller L, predicting the largest."""
    use = [p for p in pts if p.N >= MIN_FIT_N and p.t >= MIN_FIT_T] or list(pts)
    Ls = sorted({p.L for p in use})
    top = [p for p in use if p.L == Ls[-1]]
    m = _fit_machine_once(top, units_of, counts_of)
    if len(Ls) >= 2:
        m2 = _fit_machine_once([p for p in use if p.L == Ls[-2]], units_of, counts_of)
        err = math.sqrt(
            float(np.mean([(m_pred(m2, counts_of(p), units_of(p)) / p.t - 1.0) ** 2 for p in top]))
        )
        m.k_extrap = max(err, m2.rel_rms / math.sqrt(len(top))) / math.log(Ls[-1] / Ls[-2]) / use[0].dim
    m.source = f"engine runs (L = {Ls[-1]}, {len(top)} points)"
    return m


def machine_factor(pts: list[Point], machine_of, units_of, counts_of, ratio_of=None) -> tuple[float, float]:
    """(mu, rms): the weighted (samples) mean and scatter of ln(t / predicted) over the points of the two
    largest L (nearest to the sizes the plan extrapolates to), each against machine_of(point), its
    prediction times ratio_of(point) where given (the lazy path's t(lazy) / t(eager) of a point that ran
    it: the machine terms are the eager path's)."""
    Ls = sorted({p.L for p in pts})
    pts = [p for p in pts if p.L in Ls[-2:]]
    ln_ratio = np.array([math.log(p.t / (m_pred(machine_of(p), counts_of(p), units_of(p))
                                         * (ratio_of(p) if ratio_of else 1.0))) for p in pts])
    w = np.array([float(p.n) for p in pts])
    mu = float(np.sum(w * ln_ratio) / np.sum(w))
    return mu, math.sqrt(float(np.sum(w * (ln_ratio - mu) ** 2) / np.sum(w)))


def _rescaled(m: MachineFit, mu: float, rms: float, pts: list[Point], where: str) -> MachineFit:
    out = MachineFit(**m.to_json())
    out.lam, out.tau_T = m.lam * math.exp(mu), m.tau_T * math.exp(mu)
    out.rel_rms = max(rms, m.rel_rms)
    out.N_top = max(m.N_top, float(max(p.N for p in pts)))
    out.source = f"{m.source}; {where}"
    return out


def scale_machine(m: MachineFit, pts: list[Point], units_of, counts_of) -> MachineFit:
    """One factor on lam and tau_T fitted to timings of another kind (in log, weighted by samples): result
    files, whose machine may be another, or stopped runs. Only the two largest L of the points count. The
    residual scatter replaces rel_rms where it is larger."""
    mu, rms = machine_factor(pts, lambda p: m, units_of, counts_of)
    engine = pts[0].source.startswith(ENGINE)
    kind = f"{pts[0].stop} engine point(s)" if engine else "result-file point(s)"
    return _rescaled(m, mu, rms, pts, f"x{math.exp(mu):.3g} fitted to {len(pts)} {kind}")
