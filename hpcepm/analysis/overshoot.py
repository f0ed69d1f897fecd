"""Stress overshoot of a mean stress-strain curve and R_o(L), the largest x whose mean curve overshoots.

Rule (written into the report), for the n done samples sigma_i(gamma_k) of one point (in increasing sample
index), on the grid columns 0..K' where every done sample has a value:

    plateau window W = the last ceil(f (K'+1)) grid points (f = plateau_fraction, default 0.2)
    halves A, B     = the samples at even / odd positions
    k*_A (k*_B)     = argmax_k of the mean curve of half A (B) over k before W
    D_i  = sigma_i(gamma_k*) - mean_{k in W} sigma_i(gamma_k), with k* = k*_B for i in A and k*_A for i in B
    O    = <D> over all n samples,  SE(O) = sqrt(Var(D) / n)
    the point overshoots  iff  n >= 4 and O > z SE(O)                        (z = overshoot_z, default 3)

Choosing each sample's k* on the other half (cross-fitting) keeps O unbiased: picking the maximum of a noisy
flat curve on the same samples would push O above zero on every ductile curve. z = 3, not 1: R_o is the
largest x that overshoots, so one false positive among the many ductile points would misplace it; measured
on flat synthetic curves (n = 30) the false-positive rate per point is 4% at z = 2 and ~0.3% at z = 3.

R_o(L) = the largest scanned x that overshoots ("coming from large R, the first x with an overshoot");
the next scanned x (which does not) is reported as its upper bracket.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_Z = 3.0
RULE = (
    "for each point, on the grid columns where every done sample has a value, the plateau window W is the "
    "last ceil(f (K'+1)) grid points. The samples are split into halves A and B (even and odd positions in "
    "sample order); k*_A (k*_B) = argmax of half A's (B's) mean curve over the points before W. Per sample, "
    "D_i = sigma_i(gamma_k*) - mean over W of sigma_i, with k* taken from the other half (so the noisy "
    "maximum does not bias D upward). The point overshoots iff n >= 4 and <D> > z SE(<D>). "
    "R_o(L) = the largest scanned x that overshoots (the first overshoot met coming from large x); "
    "the next scanned x, which does not overshoot, is its upper bracket."
)


@dataclass
class Overshoot:
    size: float  # O
    se: float
    k_star: int  # argmax of the mean curve of all samples before the window (for display)
    plateau: float
    window_start: int
    overshoots: bool
    reason: str


def overshoot(curves: np.ndarray, plateau_fraction: float = 0.2, z: float = DEFAULT_Z) -> Overshoot:
    """Overshoot of the (n, K+1) stress curves of one point by the rule of the module docstring."""
    if not 0.0 < plateau_fraction < 1.0:
        raise ValueError(f"plateau_fraction must be in (0, 1), got {plateau_fraction}")
    curves = np.asarray(curves, dtype=np.float64)
    nan = float("nan")
    n = curves.shape[0]
    if n < 4:
        return Overshoot(nan, nan, -1, nan, -1, False, f"{n} done sample(s), need 4")
    valid = np.flatnonzero(np.all(np.isfinite(curves), axis=0))
    K1 = int(valid[-1]) + 1 if valid.size and np.array_equal(valid, np.arange(valid[-1] + 1)) else 0
    if K1 < 3:
        return Overshoot(nan, nan, -1, nan, -1, False, "fewer than 3 grid points with data in every sample")
    c = curves[:, :K1]
    w0 = K1 - max(1, math.ceil(plateau_fraction * K1))
    if w0 < 1:
        return Overshoot(nan, nan, -1, nan, -1, False, "no grid point before the plateau window")
    k_all = int(np.argmax(c.mean(axis=0)[:w0]))
    kA = int(np.argmax(c[0::2].mean(axis=0)[:w0]))
    kB = int(np.argmax(c[1::2].mean(axis=0)[:w0]))
    ks = np.where(np.arange(n) % 2 == 0, kB, kA)
    plat = c[:, w0:].mean(axis=1)
    D = c[np.arange(n), ks] - plat
    size = float(D.mean())
    se = float(D.std(ddof=1) / math.sqrt(n))
    return Overshoot(size, se, k_all, float(plat.mean()), w0, bool(size > z * se), "")


@dataclass
class OvershootOnset:
    x_o: float  # largest scanned x that overshoots (NaN if none)
    x_upper: float  # next scanned x above x_o (NaN if x_o is the largest scanned)
    reason: str


def overshoot_onset(x: np.ndarray, flags: np.ndarray, measurable: np.ndarray | None = None) -> OvershootOnset:
    """R_o from the overshoot flags at increasing x; `measurable` marks the points the rule could judge."""
    x = np.asarray(x, dtype=np.float64)
    flags = np.asarray(flags, dtype=bool)
    ok = np.ones(x.size, bool) if measurable is None else np.asarray(measurable, dtype=bool)
    x, flags = x[ok], flags[ok]
    nan = float("nan")
    if x.size == 0:
        return OvershootOnset(nan, nan, "no point with enough done samples (4) to judge an overshoot")
    idx = np.flatnonzero(flags)
    if idx.size == 0:
        return OvershootOnset(nan, nan, "no scanned x shows an overshoot: R_o is below the smallest x")
    j = int(idx[-1])
    if j == x.size - 1:
        return OvershootOnset(float(x[j]), nan, "the largest scanned x overshoots: R_o is at least that x")
    return OvershootOnset(float(x[j]), float(x[j + 1]), "")
