"""Calibration points and the fits of the engine's operation counts across (D, L, R, gamma_max).

A Point holds the per-point means of calibration samples (engine runs or result-file rows). The counts
fit (docs/PLANNING.md, "Counts"; costmodel.py for how it enters the cost) is piecewise in N: one fit

    ln C_c = b0 + b1 ln N + b2 r + b3 r^2 + b4 r ln N,   r = x - 0.4

per window of TOP_L consecutive calibrated L (weighted least squares, weights: samples per point; terms
dropped when a window has fewer than 3 distinct R (r^2, r ln N) or L (r ln N); x clamped to the window's
range), and a prediction at N uses the window whose mean ln N is nearest to ln N: beyond the largest L
the last window, extrapolated. One fit over all L would price 2D L = 2048 from L <= 256 where the count
points of large L exist (measured: the stopped counts near R_c(N), which moves with N, came out 4-5x
too high at 2D L = 1024 and 2048 from a fit of L = 64 ... 256). The last window's extrapolation term
k_extrap is measured: the window before it predicts its largest L (|error| / ln(N_top / N_next), at least
that prediction's standard error).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model import paths, stops

COUNTS = ("triggers", "sparse_steps", "events", "fft_steps", "sparse_events")
# What a result file row has: every count (sparse_events since 0.3's engine counter; an older file lacks
# that column, and a row resumed from an older engine state holds -1 there: unknown)
FILE_COUNTS = COUNTS
X0 = 0.4
TOP_L = 3  # the counts are fitted on this many of the largest L


@dataclass
class Point:
    """Per-point means of calibration samples: one (variant, dim, L, x, gamma, threads, stop). gamma is the
    samples' gamma_max; with stop dn_final they ended earlier, at their own gamma_stop."""

    variant: str
    dim: int
    L: int
    x: float
    gamma: float
    threads: int
    n: int
    counts: dict[str, float]
    t: float  # mean seconds per sample (cpu_s with one thread, wall_s otherwise), already / s(busy)
    t_sd: float  # sample standard deviation of t
    source: str = "engine"  # "engine" (units' machine) or a result file
    stop: str = stops.FULL_RUN  # the stop rule its samples ran with (hpcepm.model.stops)
    # the engine path its samples ran (hpcepm.model.paths): the calibration's own engine runs are eager;
    # a result file's rows ran the default path of their lattice (costmodel: "Engine path")
    path: str = paths.EAGER

    def to_json(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "dim": self.dim,
            "L": self.L,
            "x": self.x,
            "gamma": self.gamma,
            "threads": self.threads,
            "n": self.n,
            "t": self.t,
            "t_sd": self.t_sd,
            "source": self.source,
            "stop": self.stop,
            **({"path": self.path} if self.path != paths.EAGER else {}),
            **{c: self.counts[c] for c in COUNTS if math.isfinite(self.counts.get(c, math.nan))},
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Point:
        return cls(
            d["variant"],
            int(d["dim"]),
            int(d["L"]),
            float(d["x"]),
            float(d["gamma"]),
            int(d["threads"]),
            int(d["n"]),
            {c: float(d.get(c, math.nan)) for c in COUNTS},
            float(d["t"]),
            float(d["t_sd"]),
            d.get("source", "engine"),
            d.get("stop", stops.FULL_RUN),
            d.get("path", paths.EAGER),
        )

    @property
    def N(self) -> int:
        return self.L**self.dim


# ------------------------------------------------------------------------------------------------ counts


def _terms(lnN: np.ndarray, r: np.ndarray, names: Sequence[str]) -> np.ndarray:
    cols = {"1": np.ones_like(lnN), "lnN": lnN, "r": r, "r2": r * r, "r_lnN": r * lnN}
    return np.stack([cols[n] for n in names], axis=1)


@dataclass
class CountFit:
    names: list[str]
    coef: list[float]
    cov: list[list[float]]
    x_range: tuple[float, float]
    N_top: float
    N_next: float
    k_extrap: float  # relative error per e-fold of N beyond N_top
    lnN_mean: float  # the fit is done in lnN - lnN_mean (conditioning)

    def predict(self, N: float, x: float) -> tuple[float, float]:
        """(mean count, relative standard error) at N sites and control value x."""
        xc = min(max(x, self.x_range[0]), self.x_range[1])
        row = _terms(np.array([math.log(N) - self.lnN_mean]), np.array([xc - X0]), self.names)[0]
        ln = float(row @ np.array(self.coef))
        se = math.sqrt(max(float(row @ np.array(self.cov) @ row), 0.0))
        d = max(0.0, math.log(N / self.N_top))
        return math.exp(ln), math.hypot(se, self.k_extrap * d)

    def to_json(self) -> dict[str, Any]:
        return {
            "names": self.names,
            "coef": self.coef,
            "cov": self.cov,
            "x_range": list(self.x_range),
            "N_top": self.N_top,
            "N_next": self.N_next,
            "k_extrap": self.k_extrap,
            "lnN_mean": self.lnN_mean,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CountFit:
        return cls(
            list(d["names"]),
            [float(v) for v in d["coef"]],
            [[float(v) for v in r] for r in d["cov"]],
            (float(d["x_range"][0]), float(d["x_range"][1])),
            float(d["N_top"]),
            float(d["N_next"]),
            float(d["k_extrap"]),
            float(d["lnN_mean"]),
        )


def _wls(X: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares; covariance scaled by the residual variance (at least a 1% floor)."""
    sw = np.sqrt(w)
    beta, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
    res = y - X @ beta
    dof = max(1, X.shape[0] - X.shape[1])
    s2 = max(float(np.sum(w * res**2) / dof) / float(np.mean(w)), 1e-4)
    cov = np.linalg.pinv((X * w[:, None]).T @ X / float(np.mean(w))) * s2
    return beta, cov


def _fit_count_once(pts: list[Point], count: str) -> CountFit:
    lnN = np.log([p.N for p in pts])
    r = np.array([p.x - X0 for p in pts])
    y = np.log([max(p.counts[count], 0.5) for p in pts])
    w = np.array([float(p.n) for p in pts])
    nL, nx = len({p.L for p in pts}), len({round(p.x, 9) for p in pts})
    names = ["1"]
    if nL >= 2:
        names.append("lnN")
    if nx >= 2:
        names.append("r")
    if nx >= 3:
        names.append("r2")
    if nx >= 3 and nL >= 3:
        names.append("r_lnN")
    m = float(lnN.mean())
    X = _terms(lnN - m, r, names)
    beta, cov = _wls(X, y, w)
    Ns = sorted({p.N for p in pts})
    return CountFit(
        names,
        beta.tolist(),
        cov.tolist(),
        (min(p.x for p in pts), max(p.x for p in pts)),
        float(Ns[-1]),
        float(Ns[-2]) if len(Ns) > 1 else float(Ns[-1]),
        0.0,
        m,
    )


@dataclass
class CountFits:
    """The piecewise counts fit of the module docstring: one CountFit per window of TOP_L consecutive L."""

    pieces: list[CountFit]

    def piece(self, N: float) -> CountFit:
        """The window whose mean ln N is nearest to ln N (the first of two equally near)."""
        ln = math.log(N)
        return min(self.pieces, key=lambda f: abs(f.lnN_mean - ln))

    def predict(self, N: float, x: float) -> tuple[float, float]:
        """(mean count, relative standard error) at N sites and control value x."""
        return self.piece(N).predict(N, x)

    @property
    def k_extrap(self) -> float:
        """The extrapolation term beyond N_top (the last window's)."""
        return self.pieces[-1].k_extrap

    def to_json(self) -> dict[str, Any]:
        return {"pieces": [f.to_json() for f in self.pieces]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CountFits:
        """Also reads a calibration saved before the fits were piecewise (one fit: one piece)."""
        return cls([CountFit.from_json(f) for f in d["pieces"]] if "pieces" in d else [CountFit.from_json(d)])


def fit_count(pts: list[Point], count: str) -> CountFits:
    """The piecewise counts fit of the module docstring on `pts` (one variant, D, gamma)."""
    Ls = sorted({p.L for p in pts})
    windows = [Ls[i : i + TOP_L] for i in range(max(1, len(Ls) - TOP_L + 1))]
    # only the last window is extrapolated (beyond the largest L): it alone gets the measured k_extrap
    inner = [_fit_count_once([p for p in pts if p.L in w], count) for w in windows[:-1]]
    return CountFits([*inner, _fit_top(pts, count)])


def _fit_top(pts: list[Point], count: str) -> CountFit:
    """The fit of the TOP_L largest L, with its measured extrapolation term."""
    Ls = sorted({p.L for p in pts})
    top = [p for p in pts if p.L in Ls[-TOP_L:]]
    fit = _fit_count_once(top, count)
    if len(Ls) >= 3:
        # Extrapolation error, measured: the same fit without the largest L, predicting it.
        prev = [p for p in pts if p.L in Ls[-TOP_L - 1 : -1]]
        f2 = _fit_count_once(prev, count)
        last = [p for p in pts if p.L == Ls[-1]]
        errs, ses = [], []
        for p in last:
            pred, se = f2.predict(p.N, p.x)
            errs.append(math.log(pred / max(p.counts[count], 0.5)))
            ses.append(se)
        d = math.log(Ls[-1] ** pts[0].dim / Ls[-2] ** pts[0].dim)
        err = math.sqrt(float(np.mean(np.square(errs))))
        fit.k_extrap = max(err, float(np.mean(ses))) / d
    else:
        fit.k_extrap = 0.1  # one or two sizes only: 10% per e-fold of N, stated in the plan's notes
    return fit
