"""The cost of one sample: functional form, fit to measured task times, prediction with an uncertainty.

Per sample, in seconds of one worker (its CPU time with one FFTW thread; with several, its wall time):

    t = lam * s(D, L, busy) * [u_T C_T + u_S C_S + u_E max(C_Esp - C_S, 0) + u_F C_F] + tau_T C_T

    C_T, C_S, C_F   mean triggers, sparse steps and FFT steps of a sample (the engine's counters)
    C_Esp           mean events done in sparse steps (measured in the calibration's engine runs; for
                    result-file rows, which only have all events C_E, it is C_E times the calibrated
                    ratio C_Esp / C_E at that N, x)
    u_T, u_S, u_E, u_F
                    the unit times of the engine's operations on that very lattice (units.py: a trigger,
                    a one-site sparse step, each further site of a sparse step, one FFT step), so the
                    cache cliffs of large L are measured, not extrapolated
    lam, tau_T      >= 0, fitted per D (least squares on relative residuals) on the points of the largest
                    calibrated L: lam is the ratio of a real run to the micro-benchmarks (the cache state of
                    a run, load), tau_T the overhead per trigger and its avalanche (seconds), Python's and
                    what else grows with the trigger count there
    s(D, L, busy)   the memory-bandwidth slow-down with `busy` cores of a node at work (units.slowdown):
                    1 + (F(D, L) - 1) min(1, (busy - 1) / (P - 1)), F measured with all P cores busy
Result files given with --calibrate rescale t (lam and tau_T by one factor per D, fitted in log to the
task times of their two largest L): their machine may be another one than the units'.

Counts: ln C_c = b0 + b1 ln N + b2 r + b3 r^2 + b4 r ln N, r = x - 0.4 (x = R, or M for random_thresholds),
fitted by weighted least squares (weights: samples per point) to the per-point mean counts of each window
of three consecutive calibrated L at each (variant, D, gamma_max), a prediction at N by the window whose
mean ln N is nearest (counts.CountFits; beyond the largest L the last window's); terms are dropped when a
window has fewer than 3 distinct R (r^2, r ln N) or L (r ln N). x outside the fitted range is clamped to
it. The count points of large lattices (source machinefit.COUNTS_ONLY, measure.count_points: 2D L = 512
... 2048, 3D L = 48 ... 96, run on their default engine path) join these fits and no time fit: the
dynamics, hence the counts, is that of every machine and path. Between calibrated strains the counts
are interpolated linearly in gamma, beyond the largest they grow at the rate between the last two.

Stop rules (hpcepm.model.stops): the counts of samples stopped by dn_final are fitted apart, with the same
form, on points of stopped runs (`counts` key "variant/D/dn_final"): their mean is that of C(gamma_stop)
over the stop-strain distribution of each (D, L, x), measured whole rather than composed from a fitted
stop strain and the full runs' C(gamma), which are far from linear in gamma around yield. A stopped
sample never costs more than one run to gamma_max, so the prediction is min(stopped, full) per count.
The machine terms are fitted on full runs only (the validated fit); stopped runs use them times one
factor per D fitted to the stopped engine points (`machine` key "D/dn_final"). Result files rescale both
by one factor, fitted to all their rows, each against the terms of its own rule.

Precision (`precision: float32`): the counts are those of float64 (float32 runs other avalanche sequences
of the same statistics), the time is multiplied by the measured ratio

    p(D, L) = t(float32) / t(float64)   of engine runs of the same seeds, timed together
              (`precision` table, measure.measure_precision), linear in ln N, clamped to its end values

(no table: float64's time, with a note). Its relative error, that of the measured ratios, is interpolated
the same way.

Engine path (hpcepm.model.paths): the unit times, counts and machine terms are those of the eager path
(the lazy path has the same counters, classified as the eager path would). Where paths.chooses_lazy says
a sample runs lazy, the time is multiplied by the measured path ratio (path_ratio)

    r(D, L, stop) = t(lazy) / t(eager)   of engine runs of the same seeds, timed together
                    (`paths` table, per D and stop rule, measure.measure_paths)
    ln r linear in ln N between the measured L (a power law per segment); below the smallest measured L
    the smallest L's ratio; beyond the largest, the power law of the last two points (the gain grows with
    L: clamping would price the paper's 2D L = 4096 / 3D L = 164 at the largest measured L's gain)

and its relative error is sigma_r = sqrt(se(N)^2 + (k_r ln(N / N_top))^2) (the last term beyond N_top only,
like the counts' extrapolation term): se the measured ratios' relative error interpolated linearly in
ln N (clamped), k_r = max(sqrt(se_top^2 + se_next^2), |ln r_top - ln r_top'|) / ln(N_top / N_next), the
slope's own error and, with three or more measured L, the error of predicting the largest point from the
two before it (r_top'). No table for (D, stop): the eager time, with a note. Result-file points of a
lazy-path L (Point.path) are predicted with the ratio when they rescale the machine terms, so that a
pilot's lazy times are not divided by the ratio once in the fit and multiplied by it again in the plan.

Uncertainty of the predicted mean (one standard deviation, relative), in quadrature:
    counts     for each count, the fit's standard error at (N, x) and an extrapolation term k_c ln(N / N_top)
               (N_top the largest calibrated N), k_c = |error| / ln(N_top / N_next) of the same fit made
               without the largest L and used to predict it (at least that prediction's standard error);
               weighted by the count's share of t
    machine    the rms relative residual of the time fit, and its extrapolation term measured the same way
               (fit at the next smaller L, predict the largest)
    gamma      10 % per unit of gamma_max beyond the calibrated strains
The planner prints the mean and its 2-sigma range t exp(-+2 sigma) (sigma is that of ln t).
Sample-to-sample spread (cv): the pooled relative standard deviation of sample times at the calibrated
points.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..model import paths as engine_paths
from ..model import precisions, stops, variants
from .counts import COUNTS, CountFits, Point, fit_count
from .machinefit import (
    COUNTS_ONLY,
    ENGINE,
    MIN_FIT_N,
    MIN_FIT_T,
    MachineFit,
    _design,
    _rescaled,
    fit_machine,
    m_pred,
    machine_factor,
)
from .units import UNIT_NAMES, interp_lin_logx, interp_loglog

FORMAT = "hpcepm-plan-calibration"
FORMAT_VERSION = 1
GAMMA_EXTRAP = 0.10  # relative uncertainty per unit strain beyond the calibrated gamma range
PATH_SE_ONE = 0.10  # relative error of a path ratio measured on one seed (no spread to measure it by)


class CalibrationError(InputError):
    """A calibration that cannot serve a prediction (missing dimension, too few points, bad file)."""


# --------------------------------------------------------------------------------------------- the model


@dataclass
class Prediction:
    seconds: float  # mean seconds per sample of one worker
    rel_sigma: float  # one standard deviation of that mean, relative
    cv: float  # sample-to-sample relative spread
    counts: dict[str, float]
    shares: dict[str, float]  # fraction of t per term
    notes: list[str] = field(default_factory=list)

    @property
    def sigma(self) -> float:
        return self.seconds * self.rel_sigma


@dataclass
class CostModel:
    units: dict[str, dict[str, dict[str, list[float]]]]  # threads key -> dim -> table
    slowdown: dict[str, Any]
    points: list[Point]
    machine: dict[str, MachineFit]  # dim -> fit
    counts: dict[str, dict[str, dict[str, CountFits]]]  # "variant/dim" -> gamma str -> count -> fit
    cv: dict[str, float]
    meta: dict[str, Any]
    # precision -> dim -> {"L": [...], "factor": [t(precision) / t(float64)], "rel_se": [...]}
    precision: dict[str, dict[str, dict[str, list[float]]]] = field(default_factory=dict)
    # dim -> stop rule -> {"L": [...], "factor": [t(lazy) / t(eager)], "rel_se": [...]}
    paths: dict[str, dict[str, dict[str, list[float]]]] = field(default_factory=dict)

    # ---- units
    def unit_times(self, dim: int, L: int, threads: int = 1) -> tuple[dict[str, float], list[str]]:
        notes = []
        keys = sorted(int(k) for k in self.units)
        usable = [k for k in keys if k <= threads] or keys[:1]
        k = max(usable)
        if k != threads:
            notes.append(f"unit times for {threads} FFTW threads not measured: those of {k} are used")
        tab = self.units[str(k)].get(str(dim))
        if tab is None:
            raise CalibrationError(f"the calibration has no unit times for D={dim}")
        if not tab["L"][0] <= L <= tab["L"][-1]:
            notes.append(
                f"D={dim} L={L} outside the measured unit times (L {tab['L'][0]}..{tab['L'][-1]}): "
                "power law of the end segment"
            )
        return {n: interp_loglog(L, tab["L"], tab[n]) for n in UNIT_NAMES}, notes

    def slowdown_factor(self, dim: int, L: int, busy: int) -> float:
        """s(D, L, busy) of the module docstring."""
        P = int(self.slowdown.get("procs", 1))
        tab = self.slowdown.get(str(dim))
        if busy <= 1 or P <= 1 or not tab:
            return 1.0
        F = interp_lin_logx(L, tab["L"], tab["factor"])
        return 1.0 + (F - 1.0) * min(1.0, (busy - 1) / (P - 1))

    def precision_factor(self, dim: int, L: int, precision: str) -> tuple[float, float, list[str]]:
        """(p(D, L), its relative error, notes) of the module docstring; (1, 0, []) for the reference
        precision (precisions.DEFAULT, float64), which the unit times are measured in."""
        if precision == precisions.DEFAULT:
            return 1.0, 0.0, []
        tab = self.precision.get(precision, {}).get(str(dim))
        if not tab:
            return 1.0, 0.0, [f"no {precision} timing in the calibration (D={dim}): float64's time is used "
                              "(measure it with python -m hpcepm.plan.calibrate --precision-only)"]
        notes = []
        if not tab["L"][0] <= L <= tab["L"][-1]:
            notes.append(f"D={dim} L={L} outside the measured {precision} speed ratios (L {tab['L'][0]}.."
                         f"{tab['L'][-1]}): the nearest end's is used")
        return interp_lin_logx(L, tab["L"], tab["factor"]), interp_lin_logx(L, tab["L"], tab["rel_se"]), notes

    def path_factor(self, dim: int, L: int, stop: str, precision: str = precisions.DEFAULT
                    ) -> tuple[float, float, list[str]]:
        """(r(D, L, stop), its relative error, notes) of the module docstring where the sample runs the
        lazy path (paths.chooses_lazy), (1, 0, []) where it runs the eager one."""
        if not engine_paths.chooses_lazy(dim, L, precision):
            return 1.0, 0.0, []
        return self.lazy_ratio(dim, L, stop)

    def lazy_ratio(self, dim: int, L: int, stop: str) -> tuple[float, float, list[str]]:
        """(r(D, L, stop), its relative error, notes) of a sample that ran the lazy path; (1, 0, a note)
        without a table for (D, stop)."""
        tab = self.paths.get(str(dim), {}).get(stop)
        if not tab or not tab.get("L"):
            return 1.0, 0.0, [f"D={dim} L >= {engine_paths.LAZY_MIN_L[dim]} runs the lazy engine path, but "
                              f"the calibration has no lazy / eager timing for D={dim}, stop {stop}: the "
                              "eager path's time is used (measure it with python -m hpcepm.plan.calibrate "
                              "--paths-only)"]
        notes = []
        if L > tab["L"][-1]:
            notes.append(f"D={dim} L > {tab['L'][-1]}, stop {stop}: beyond the measured lazy / eager path "
                         + ("ratios, the power law in N of the last two measured L extrapolated"
                            if len(tab["L"]) > 1 else f"ratio, the one of L = {tab['L'][0]} kept"))
        r, se = path_ratio(L**dim, [x**dim for x in tab["L"]], tab["factor"], tab["rel_se"])
        return r, se, notes

    # ---- counts
    def _count_fits(self, variant: str, dim: int, stop: str = stops.FULL_RUN
                    ) -> tuple[dict[str, dict[str, CountFits]], list[str]]:
        key = _ckey(variant, dim, stop)
        if key in self.counts:
            return self.counts[key], []
        alt = _ckey(variants.DEFAULT, dim, stop)
        if alt in self.counts:
            return self.counts[alt], [
                f"no counts calibrated for variant {variant}"
                + ("" if stop == stops.FULL_RUN else f", stop {stop}")
                + ": those of standard are used (calibrate with a pilot of this variant)"
            ]
        raise CalibrationError(f"the calibration has no counts for D={dim}"
                               + ("" if stop == stops.FULL_RUN else f" with stop {stop}"))

    def predict_counts(
        self, variant: str, dim: int, L: int, x: float, gamma: float, stop: str = stops.FULL_RUN
    ) -> tuple[dict[str, tuple[float, float]], list[str]]:
        """{count: (mean, relative se)} at gamma_max = gamma, for samples of stop rule `stop` (module
        docstring)."""
        if stop != stops.FULL_RUN:
            return self._predict_stopped(variant, dim, L, x, gamma, stop)
        fits, notes = self._count_fits(variant, dim)
        gs = sorted(float(g) for g in fits)
        N = L**dim

        def at(g: float) -> dict[str, tuple[float, float]]:
            f = fits[_gkey(g)]
            return {c: f[c].predict(N, x) for c in COUNTS}

        out: dict[str, tuple[float, float]] = {}
        if any(abs(g - gamma) < 1e-9 for g in gs):
            return at(min(gs, key=lambda g: abs(g - gamma))), notes
        if gs[0] < gamma < gs[-1]:
            j = int(np.searchsorted(gs, gamma))
            g0, g1 = gs[j - 1], gs[j]
            a, b = at(g0), at(g1)
            t = (gamma - g0) / (g1 - g0)
            for c in COUNTS:
                out[c] = ((1 - t) * a[c][0] + t * b[c][0], (1 - t) * a[c][1] + t * b[c][1])
            return out, notes
        if gamma > gs[-1]:
            extra = GAMMA_EXTRAP * (gamma - gs[-1])
            notes.append(
                f"gamma_max={gamma:g} beyond the calibrated strains (<= {gs[-1]:g}): counts extrapolated "
                "at the last rate"
            )
            if len(gs) >= 2:
                a, b = at(gs[-2]), at(gs[-1])
                for c in COUNTS:
                    rate = (b[c][0] - a[c][0]) / (gs[-1] - gs[-2])
                    out[c] = (b[c][0] + rate * (gamma - gs[-1]), math.hypot(b[c][1], extra))
            else:
                b = at(gs[-1])
                out = {c: (b[c][0] * gamma / gs[-1], math.hypot(b[c][1], extra)) for c in COUNTS}
            return out, notes
        notes.append(
            f"gamma_max={gamma:g} below the calibrated strains (>= {gs[0]:g}): counts scaled by gamma"
        )
        b = at(gs[0])
        return {c: (b[c][0] * gamma / gs[0], math.hypot(b[c][1], GAMMA_EXTRAP)) for c in COUNTS}, notes

    def _predict_stopped(self, variant: str, dim: int, L: int, x: float, gamma: float, stop: str
                         ) -> tuple[dict[str, tuple[float, float]], list[str]]:
        """Counts of stopped samples: the stopped fit at its calibrated gamma_max nearest to `gamma`, capped
        per count by the full run's counts at `gamma` (a stopped sample never does more)."""
        fits, notes = self._count_fits(variant, dim, stop)
        g = min(fits, key=lambda k: abs(float(k) - gamma))
        N = L**dim
        full, n2 = self.predict_counts(variant, dim, L, x, gamma)
        out = {}
        for c in COUNTS:
            m, se = fits[g][c].predict(N, x)
            out[c] = (m, se) if m <= full[c][0] else full[c]
        return out, notes + [m for m in n2 if m not in notes]

    # ---- time
    def predict(
        self,
        dim: int,
        L: int,
        x: float,
        gamma: float,
        threads: int = 1,
        busy: int = 1,
        variant: str = variants.DEFAULT,
        stop: str = stops.FULL_RUN,
        precision: str = precisions.DEFAULT,
    ) -> Prediction:
        """Mean seconds per sample of one worker, with its uncertainty (module docstring). A stopped sample
        is never predicted dearer than a full one (its counts are capped, and so is its time)."""
        if stop != stops.FULL_RUN:
            full = self.predict(dim, L, x, gamma, threads, busy, variant, precision=precision)
            pr = self._predict(dim, L, x, gamma, threads, busy, variant, stop, precision)
            return pr if pr.seconds <= full.seconds else full
        return self._predict(dim, L, x, gamma, threads, busy, variant, stop, precision)

    def _predict(self, dim: int, L: int, x: float, gamma: float, threads: int, busy: int, variant: str,
                 stop: str, precision: str = precisions.DEFAULT) -> Prediction:
        counts, notes = self.predict_counts(variant, dim, L, x, gamma, stop)
        u, n2 = self.unit_times(dim, L, threads)
        notes += n2
        m = self.machine.get(str(dim))
        if m is None:
            raise CalibrationError(f"the calibration has no time fit for D={dim}")
        if stop != stops.FULL_RUN:
            m = self.machine.get(f"{dim}/{stop}", m)
        slow = self.slowdown_factor(dim, L, busy)
        c = {k: v[0] for k, v in counts.items()}
        t = m_pred(m, c, u, slow)
        parts, T = _design(c, u)
        parts = {k: m.lam * slow * v for k, v in parts.items()}
        parts["triggers"] += m.tau_T * T
        shares = {k: v / t for k, v in parts.items()}
        # sensitivity of ln t to ln C: the sparse-events term depends on C_Esp - C_S
        sens = dict(shares)
        de = max(c["sparse_events"] - c["sparse_steps"], 1e-9)
        sens["sparse_events"] = shares["sparse_events"] * c["sparse_events"] / de
        sens["sparse_steps"] = shares["sparse_steps"] - shares["sparse_events"] * c["sparse_steps"] / de
        var = sum((sens[k] * counts[k][1]) ** 2 for k in sens)
        d = max(0.0, math.log(L**dim / m.N_top)) if m.N_top > 0 else 0.0
        var += m.rel_rms**2 + (m.k_extrap * d) ** 2
        pf, pf_se, n3 = self.precision_factor(dim, L, precision)
        rf, rf_se, n4 = self.path_factor(dim, L, stop, precision)
        var += pf_se**2 + rf_se**2
        notes += n3 + n4
        return Prediction(t * pf * rf, math.sqrt(var), self.cv.get(str(dim), 0.2), c, shares, notes)

    def counts_of(self, p: Point) -> dict[str, float]:
        """p's mean counts, with sparse_events estimated (module docstring) where p lacks it."""
        if math.isfinite(p.counts.get("sparse_events", math.nan)):
            return p.counts
        pc, _ = self.predict_counts(p.variant, p.dim, p.L, p.x, p.gamma, p.stop)
        ratio = pc["sparse_events"][0] / max(pc["events"][0], 1e-9)
        return {**p.counts, "sparse_events": min(1.0, ratio) * p.counts["events"]}

    # ---- I/O
    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "meta": self.meta,
            "units": self.units,
            "slowdown": self.slowdown,
            "machine": {k: v.to_json() for k, v in self.machine.items()},
            "counts": {
                k: {g: {c: f.to_json() for c, f in cf.items()} for g, cf in v.items()}
                for k, v in self.counts.items()
            },
            "cv": self.cv,
            "points": [p.to_json() for p in self.points],
            "precision": self.precision,
            **({"paths": self.paths} if self.paths else {}),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CostModel:
        if d.get("format") != FORMAT:
            raise CalibrationError(f"not an hpcepm planning calibration (format {d.get('format')!r})")
        if int(d.get("format_version", 0)) > FORMAT_VERSION:
            raise CalibrationError(
                f"calibration format_version {d['format_version']} is newer than this hpcepm"
            )
        return cls(
            units=d["units"],
            slowdown=d["slowdown"],
            points=[Point.from_json(p) for p in d["points"]],
            machine={k: MachineFit.from_json(v) for k, v in d["machine"].items()},
            counts={
                k: {g: {c: CountFits.from_json(f) for c, f in cf.items()} for g, cf in v.items()}
                for k, v in d["counts"].items()
            },
            cv={k: float(v) for k, v in d["cv"].items()},
            meta=d.get("meta", {}),
            precision=d.get("precision", {}),  # absent in calibrations made before float32 was priced
            paths=d.get("paths", {}),  # absent in calibrations made before the lazy path was priced
        )

    def save(self, path: str | Path) -> None:
        """Write the calibration JSON to `path` (its folder made if missing) by tools.files.atomic_write."""
        from ..tools.files import atomic_write

        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n"
        atomic_write(p, lambda tmp: tmp.write_text(text))

    @classmethod
    def load(cls, path: str | Path) -> CostModel:
        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except (OSError, ValueError, KeyError, TypeError) as e:
            if isinstance(e, CalibrationError):
                raise
            raise CalibrationError(f"{path}: unreadable calibration ({e})") from None


def path_ratio(N: float, Ns: list[float], factors: list[float], rel_se: list[float]) -> tuple[float, float]:
    """(r, sigma_r) of the module docstring's path ratio at N sites, from the ratios `factors` measured at
    the sizes Ns (ascending) with relative errors `rel_se`."""
    lN = np.log(np.asarray(Ns, dtype=float))
    lr = np.log(np.asarray(factors, dtype=float))
    x = math.log(N)
    se = float(np.interp(x, lN, np.asarray(rel_se, dtype=float)))
    if x <= lN[0] or lN.size == 1:
        return float(factors[0]), se
    i = int(min(np.searchsorted(lN, x) - 1, lN.size - 2))  # the segment of x; beyond the largest, the last
    slope = (lr[i + 1] - lr[i]) / (lN[i + 1] - lN[i])
    r = float(math.exp(lr[i] + slope * (x - lN[i])))
    if x <= lN[-1]:
        return r, se
    span = lN[-1] - lN[-2]
    err = math.hypot(rel_se[-1], rel_se[-2])  # the slope's own error, times span
    if lN.size >= 3:  # the two points before the largest, extended to it: how far off that was
        s0 = (lr[-2] - lr[-3]) / (lN[-2] - lN[-3])
        err = max(err, abs(float(lr[-2] + s0 * span - lr[-1])))
    return r, math.hypot(se, err / span * (x - lN[-1]))


def _gkey(g: float) -> str:
    return f"{g:.6g}"


def _ckey(variant: str, dim: int, stop: str = stops.FULL_RUN) -> str:
    """The `counts` key: "variant/D" for runs to gamma_max (as before stop rules), "variant/D/stop" else."""
    return f"{variant}/{dim}" if stop == stops.FULL_RUN else f"{variant}/{dim}/{stop}"


def build(
    points: list[Point],
    units: dict,
    slowdown: dict,
    meta: dict,
    machine_prior: dict[str, MachineFit] | None = None,
    precision: dict | None = None,
    paths: dict | None = None,
) -> CostModel:
    """Fit everything from calibration points (module docstring). Points of source 'engine' were timed on
    the machine of `units` and fit lam, tau_T; result-file points only rescale them (`scale_machine`),
    on top of `machine_prior` where a dimension has no engine points. `precision`: the measured speed
    ratios of other precisions (CostModel.precision), `paths` the lazy / eager ones (CostModel.paths),
    kept as they are; a lazy-path result-file point is predicted with its ratio (path_factor)."""
    model = CostModel(units, slowdown, points, {}, {}, {}, meta, dict(precision or {}), dict(paths or {}))
    groups: dict[tuple[str, int, str, str], list[Point]] = {}
    for p in points:
        if p.stop == stops.FULL_RUN and p.source.startswith(ENGINE + ":"):
            continue  # a timing reference of stopped runs (their seeds repeat the fit's own samples)
        groups.setdefault((p.variant, p.dim, _gkey(p.gamma), p.stop), []).append(p)
    fallback: dict[tuple[str, int, str], dict[str, CountFits]] = {}
    for (variant, dim, g, stop), pts in sorted(
        groups.items(),
        key=lambda kv: (kv[0][3] != stops.FULL_RUN, kv[0][3], kv[0][0], kv[0][1], float(kv[0][2])),
    ):
        fits = {}
        for c in COUNTS:
            have = [p for p in pts if math.isfinite(p.counts.get(c, math.nan))]
            if len({p.L for p in have}) >= 1:
                fits[c] = fit_count(have, c)
        if "sparse_events" not in fits:  # result files only: the nearest calibrated strain's fit
            base = variants.DEFAULT
            near = next((fallback[k] for k in ((variant, dim, stop), (base, dim, stop),
                                               (variant, dim, stops.FULL_RUN), (base, dim, stops.FULL_RUN))
                         if k in fallback), None)
            if near is None:
                continue
            fits["sparse_events"] = near["sparse_events"]
        fallback[(variant, dim, stop)] = fits
        model.counts.setdefault(_ckey(variant, dim, stop), {})[g] = fits
    for dim in sorted({p.dim for p in points}):

        def units_of(p: Point) -> dict[str, float]:
            return model.unit_times(p.dim, p.L, p.threads)[0]

        eng = [p for p in points if p.dim == dim and p.source == ENGINE and p.stop == stops.FULL_RUN]
        other = [p for p in points if p.dim == dim and not p.source.startswith(ENGINE)]
        if eng:
            m = fit_machine(eng, units_of, model.counts_of)
        elif machine_prior and str(dim) in machine_prior:
            m = MachineFit(**machine_prior[str(dim)].to_json())
        else:
            raise CalibrationError(f"no timings to fit the machine terms of D={dim}")
        # Stopped runs: the full runs' terms times one factor, the ratio of how the stopped engine points
        # and the full ones timed with them (same machine, same session: source "engine:<tag>") stand to
        # the full machine fit; without such full points, the stopped points' own ratio. Kept from the
        # prior where this calibration has none.
        stop_m: dict[str, MachineFit] = {}
        for rule in sorted({p.stop for p in points if p.stop != stops.FULL_RUN}):
            se = [p for p in points if p.dim == dim and p.source.startswith(ENGINE) and p.stop == rule
                  and p.source != COUNTS_ONLY]
            if not se:
                continue
            mu, rms = machine_factor(se, lambda p, m=m: m, units_of, model.counts_of)
            ref = [p for p in points if p.dim == dim and p.stop == stops.FULL_RUN and p.source != ENGINE
                   and p.source in {q.source for q in se}]
            mu0 = machine_factor(ref, lambda p, m=m: m, units_of, model.counts_of)[0] if ref else 0.0
            what = (f"x{math.exp(mu - mu0):.3g} = {rule} / full engine points timed together "
                    f"({len(se)} / {len(ref)})" if ref else f"x{math.exp(mu):.3g} fitted to {len(se)} {rule} "
                    "engine point(s)")
            stop_m[rule] = _rescaled(m, mu - mu0, rms, se, what)
        for key, prior in (machine_prior or {}).items():
            d, _, rule = key.partition("/")
            if rule and int(d) == dim and rule not in stop_m:
                stop_m[rule] = MachineFit(**prior.to_json())
        if other:
            def machine_of(p: Point, m=m, stop_m=stop_m) -> MachineFit:
                return stop_m.get(p.stop, m)

            def ratio_of(p: Point) -> float:
                return model.lazy_ratio(p.dim, p.L, p.stop)[0] if p.path == engine_paths.LAZY else 1.0

            mu, rms = machine_factor(other, machine_of, units_of, model.counts_of, ratio_of)
            where = f"x{math.exp(mu):.3g} fitted to {len(other)} result-file point(s)"
            top = sorted({p.L for p in other})[-2:]  # the L machine_factor fits at
            model.meta.setdefault("result_factor", {})[str(dim)] = {
                "factor": math.exp(mu), "rms": rms, "L": top,
                "tasks": int(sum(p.n for p in other if p.L in top)),
                "files": sorted({p.source for p in other})}
            m = _rescaled(m, mu, rms, other, where)
            stop_m = {r: _rescaled(v, mu, rms, other, where) for r, v in stop_m.items()}
        for rule, v in stop_m.items():
            model.machine[f"{dim}/{rule}"] = v
        model.machine[str(dim)] = m
        rel = [
            p.t_sd / p.t
            for p in points
            if p.dim == dim and p.n >= 2 and p.t >= MIN_FIT_T and p.N >= MIN_FIT_N
            and p.stop == stops.FULL_RUN and p.source != COUNTS_ONLY
        ]
        model.cv[str(dim)] = float(np.sqrt(np.mean(np.square(rel)))) if rel else 0.2
    return model


