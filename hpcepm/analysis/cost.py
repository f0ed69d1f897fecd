"""Statistical error against run time (CPU-seconds, tasks/cpu_s summed over done samples).

Per point, with its done samples in increasing sample index:

    error          = relative error of chi_dis(dn_max) = err(chi_dis) / chi_dis (bootstrap, stats.py)
    subsample k    = the first k samples: CPU cost t_k = sum of their cpu_s, and their error e_k
                     (bootstrap with its own seeded stream, purpose 1 of stats.bootstrap_rng)
    slope          = least-squares slope s of log e_k against log t_k (-1/2 for pure statistical error)
    projection     = with e ~ t^(-1/2):  t_target = t_spent (e / E)^2,  n_target = ceil(n (e / E)^2)
                     for the target relative error E (--target-error); extra = max(0, t_target - t_spent)
    with the slope = t_spent (e / E)^(-1/s), where s < SLOPE_MIN_USABLE (else undefined)
    unreliable     = n < MIN_SAMPLES_RELIABLE, or |s + 1/2| > SLOPE_TOLERANCE, or s undefined: the
                     t^(-1/2) law is the large-n law of a variance's error; few samples or a measured slope
                     far from it mean the projection is an extrapolation of something else

Per L, the quantities the paper's fits use (`peak_cost`): the peak of chi_dis(dn_max), its height H and
position x_c (peaks.py, with bootstrap errors err(H), err(x_c)). Subsample f = the first ceil(f n_p)
samples of every point p of that L, for PEAK_FRACTIONS f up to 1 (each point's replicates from purpose 3
of stats.bootstrap_rng): CPU cost t_f = the sum of those samples' cpu_s, errors err_f(H) / H and
err_f(x_c). Slopes and projections as above, for the relative error of H against E and for err(x_c)
against the absolute target E_x (--target-rc-error), each flagged like a point (n = the smallest
sample count of the L). Per L as before: the sums of t_spent and of max(t_spent, t_target) over its
points, the largest point error and the median point slope.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model import variants
from .peaks import peak_with_errors
from .reader import CampaignData
from .stats import PointStats, bootstrap_rng, bootstrap_variances

MIN_SAMPLES_RELIABLE = 100
SLOPE_TOLERANCE = 0.25  # |slope + 1/2| above which the t^-1/2 projection is flagged
SLOPE_MIN_USABLE = -0.1  # slopes at or above this (flat or rising errors) give no slope projection
PEAK_FRACTIONS = 6  # subsamples of the per-L peak-error curve


@dataclass
class PointCost:
    dim: int
    L: int
    x: float
    n: int
    cpu_s: float
    rel_err: float
    se_mean: float
    slope: float
    cpu_target: float
    n_target: float
    k: np.ndarray = field(repr=False)
    cpu_k: np.ndarray = field(repr=False)
    err_k: np.ndarray = field(repr=False)
    cpu_target_slope: float = float("nan")  # the projection with the measured slope
    unreliable: str = ""  # why the projection is not to be trusted, else empty


def subsample_sizes(n: int, count: int = 8, smallest: int = 4) -> np.ndarray:
    """Geometrically spaced k in [min(smallest, n), n], distinct, always ending at n."""
    if n < 2:
        return np.zeros(0, dtype=np.int64)
    lo = min(smallest, n)
    return np.unique(np.round(np.geomspace(lo, n, count)).astype(np.int64))


def log_slope(t: np.ndarray, e: np.ndarray) -> float:
    """Least-squares slope of log e against log t over the finite positive pairs (NaN with < 2)."""
    t, e = np.asarray(t, dtype=float), np.asarray(e, dtype=float)
    ok = np.isfinite(e) & (e > 0) & np.isfinite(t) & (t > 0)
    if ok.sum() < 2 or np.unique(t[ok]).size < 2:
        return float("nan")
    return float(np.polyfit(np.log(t[ok]), np.log(e[ok]), 1)[0])


def project(t: float, e: float, target: float, slope: float) -> tuple[float, float]:
    """(t_target with e ~ t^-1/2, t_target with e ~ t^slope) for error e after CPU time t (module doc)."""
    nan = float("nan")
    if not (math.isfinite(e) and math.isfinite(t) and e > 0):
        return nan, nan
    half = t * (e / target) ** 2
    usable = math.isfinite(slope) and slope < SLOPE_MIN_USABLE
    measured = t * (e / target) ** (-1.0 / slope) if usable else nan
    return half, measured


def unreliable_reason(n: int, slope: float) -> str:
    """Why a projection from n samples with measured slope `slope` is unreliable ('' if it is not)."""
    why = []
    if n < MIN_SAMPLES_RELIABLE:
        why.append(f"n = {n} < {MIN_SAMPLES_RELIABLE}")
    if not math.isfinite(slope):
        why.append("no measured slope")
    elif abs(slope + 0.5) > SLOPE_TOLERANCE:
        why.append(f"measured slope {slope:.2f} is not -1/2 within {SLOPE_TOLERANCE}")
    return "; ".join(why)


def point_cost(c: CampaignData, p: PointStats, target: float, bootstrap: int, seed: int) -> PointCost:
    """Error-vs-CPU curve and projection of one point (rules in the module docstring)."""
    if not (target > 0 and math.isfinite(target)):
        raise ValueError(f"target_error must be a finite number > 0, got {target}")
    nan = float("nan")
    o = p.obs["dn_max"]
    rel = o.chi_err / o.chi if o.chi > 0 else nan
    x = c.dn_max[p.rows]
    cpu = np.cumsum(c.cpu_s[p.rows])
    ks = subsample_sizes(p.n_done)
    key = variants.seed_value(c.variant, p.R, p.M)
    rng = bootstrap_rng(seed, p.dim, p.L, key, purpose=1)
    errs = []
    for k in ks:
        vb = bootstrap_variances(x[:k, None], bootstrap, rng)[:, 0]
        v = float(np.var(x[:k], ddof=1))
        errs.append(float(np.std(vb, ddof=1)) / v if v > 0 else nan)
    err_k = np.array(errs, dtype=float)
    cpu_k = cpu[ks - 1] if ks.size else np.zeros(0)
    slope = log_slope(cpu_k, err_k)
    factor = (rel / target) ** 2 if math.isfinite(rel) else nan
    _, t_slope = project(p.cpu_s, rel, target, slope)
    return PointCost(
        dim=p.dim, L=p.L, x=p.x, n=p.n_done, cpu_s=p.cpu_s, rel_err=rel, se_mean=o.se, slope=slope,
        cpu_target=p.cpu_s * factor,
        n_target=float(math.ceil(p.n_done * factor)) if math.isfinite(factor) else nan,
        k=ks, cpu_k=cpu_k, err_k=err_k, cpu_target_slope=t_slope,
        unreliable=unreliable_reason(p.n_done, slope),
    )


@dataclass
class PeakProjection:
    """Error of one peak quantity against CPU time, and its projection to a target."""

    what: str  # 'height' (relative error) or 'x_c' (absolute error)
    target: float
    err: float  # at all samples
    slope: float
    cpu_target: float  # e ~ t^-1/2
    cpu_target_slope: float  # e ~ t^slope
    unreliable: str
    err_f: np.ndarray = field(repr=False)  # per subsample


@dataclass
class PeakCost:
    dim: int
    L: int
    cpu_s: float
    n_min: int
    fractions: np.ndarray = field(repr=False)
    cpu_f: np.ndarray = field(repr=False)
    height: PeakProjection = field(repr=False)
    x_c: PeakProjection = field(repr=False)


def peak_cost(c: CampaignData, points: list[PointStats], target: float, target_x: float, bootstrap: int,
              seed: int) -> PeakCost | None:
    """Error of the chi_dis(dn_max) peak's height and position against CPU time for one L (module doc);
    None when the L has fewer than 3 points with 2 samples."""
    pts = [p for p in points if p.n_done >= 2]
    if len(pts) < 3:
        return None
    n_min = min(p.n_done for p in pts)
    f_lo = min(1.0, max(4.0 / n_min, 0.1))
    fractions = np.unique(np.geomspace(f_lo, 1.0, PEAK_FRACTIONS)) if f_lo < 1.0 else np.array([1.0])
    x = np.array([p.x for p in pts])
    rngs = [bootstrap_rng(seed, p.dim, p.L, variants.seed_value(c.variant, p.R, p.M), purpose=3) for p in pts]
    cpu_f, eh, ex = [], [], []
    for f in fractions:
        chi, chi_err, boot, t = [], [], [], 0.0
        for p, rng in zip(pts, rngs, strict=True):
            k = max(2, math.ceil(f * p.n_done))
            rows = p.rows[:k]
            v = c.dn_max[rows]
            vb = bootstrap_variances(v[:, None], bootstrap, rng)[:, 0] * p.N
            chi.append(p.N * float(np.var(v, ddof=1)))
            chi_err.append(float(np.std(vb, ddof=1)))
            boot.append(vb)
            t += float(np.sum(c.cpu_s[rows]))
        ps = peak_with_errors(x, np.array(chi), np.stack(boot, axis=1), np.array(chi_err))
        cpu_f.append(t)
        h = ps.peak.height
        eh.append(ps.height_err / h if math.isfinite(ps.peak.x_c) and h > 0 else float("nan"))
        ex.append(ps.x_c_err if math.isfinite(ps.peak.x_c) else float("nan"))
    cpu_f_a = np.array(cpu_f)
    out = []
    for what, errs, tgt in (("height", np.array(eh), target), ("x_c", np.array(ex), target_x)):
        slope = log_slope(cpu_f_a, errs)
        half, measured = project(cpu_f_a[-1], float(errs[-1]), tgt, slope)
        out.append(PeakProjection(what, tgt, float(errs[-1]), slope, half, measured,
                                  unreliable_reason(n_min, slope), errs))
    return PeakCost(pts[0].dim, pts[0].L, float(cpu_f_a[-1]), n_min, fractions, cpu_f_a, out[0], out[1])


@dataclass
class LCost:
    dim: int
    L: int
    cpu_s: float
    max_rel_err: float
    median_slope: float
    cpu_projected: float  # sum over points of max(spent, target)
    cpu_extra: float
    unreliable_points: int = 0  # points whose projection is flagged


def per_L_cost(costs: list[PointCost]) -> list[LCost]:
    out = []
    for d, L in sorted({(pc.dim, pc.L) for pc in costs}):
        sel = [pc for pc in costs if pc.dim == d and pc.L == L]
        spent = float(sum(pc.cpu_s for pc in sel))
        errs = np.array([pc.rel_err for pc in sel])
        slopes = np.array([pc.slope for pc in sel])
        proj = [max(pc.cpu_s, pc.cpu_target) for pc in sel if math.isfinite(pc.cpu_target)]
        projected = float(sum(proj)) if len(proj) == len(sel) else float("nan")
        out.append(LCost(
            d, L, spent,
            float(np.nanmax(errs)) if np.isfinite(errs).any() else float("nan"),
            float(np.nanmedian(slopes)) if np.isfinite(slopes).any() else float("nan"),
            projected, projected - spent, sum(1 for pc in sel if pc.unreliable),
        ))
    return out
