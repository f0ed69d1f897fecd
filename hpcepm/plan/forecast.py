"""The error forecast of `--plan`: per (D, L) of a job, which of the paper's quantities it serves and the
error each will have, before anything runs.

Quantities (x = the analysis axis, R; 1/M for random_thresholds):

    R_c(L)           the chi_dis(Delta n_max) peak position      served by the points around the peak
    peak height      chi_dis at the peak (relative error)        the same points
    FWHM crossings   the half-maximum crossings x_c - h_l, x_c + h_r inside the job's x values, and the
                     relative error of chi_dis there (the collapse's tails)
    R_o(L)           the zero crossing of the mean stress overshoot O (analysis/overshoot.py)   full curves
    stress-strain    the mean stress curves (SE of O: s_D / sqrt(n))                            full curves

Measured per (D, L), from a result file (`measure`: a pilot's `--calibrate FILE`, or the packaged table
hpcepm/plan/forecast.json, made by scripts/forecast_table.py from jobs/forecast-2d.yaml and -3d.yaml):

    n_pk    median samples per point over the points inside the half-maximum crossings
    c_rc    = err(x_c) sqrt(n_pk) / FWHM,   c_h = (err(height) / height) sqrt(n_pk),
    c_chi   = median over those points of (err(chi) / chi) sqrt(n)        (bootstrap errors, 200 replicates)
    s_D     the per-sample scatter of O's D_i (SE(O) sqrt(n)), median over the judged full-curve points of
            the descent of O (below)
    slope   |dO/dx| on the descent of O: least squares over the judged points from the argmax of O up to
            and including the first point with O <= 0 (2 or more)
    x_o     R_o(L) (overshoot.onset_from_above); where undefined, x_top + O_top / slope from the descent
            (O's linear extrapolation to zero), said so

Predicted at the job's L (rules, printed with the forecast): a measured L uses its own values; another L
takes them from the largest measured L of its D, L_top:

    x_c(L)      the paper's R_c(N) where the variant has a paper (analysis/paper.py), else x_c(L_top)
    half widths h(L) = h(L_top) (L / L_top)^(-1/nu) x_c(L) / x_c(L_top)   (the FWHM in r ~ L^(-1/nu); nu
                the paper's, else FALLBACK_NU)
    c_rc, c_h, c_chi   held at L_top's (the per-sample scatter of chi_dis relative to itself)
    s_D(L) = s_D(L_top) (L / L_top)^(-a),  slope(L) = slope(L_top) (L / L_top)^(-b): a and b fitted
                (log-log) over the measured L of that D where 2 or more have them, else a = the
                packaged table's, b = 0
    x_o(L)      both the paper's R_o where it gives one (flat in N) and x_o(L_top) (this engine's, flat in
                N too): R_o is forecast at each and the worse forecast kept (the job must measure R_o
                wherever it lies)

Errors at the job's n (analysis/samples.py: error ~ 1/sqrt(n), the one rule the report's headline uses):

    err x_c = c_rc FWHM(L) / sqrt(n),   rel err height = c_h / sqrt(n),   n = median samples per point of
              the job's x values inside the predicted crossings (none: the job does not serve the peak)
    FWHM      each predicted crossing inside [min x, max x] of the job's values at L; rel err of chi_dis
              at the crossing = c_chi / sqrt(n at the job's x nearest it)
    R_o       full-curve points only (stop: gamma_max). O(x) = slope (x_o - x). Measurable iff a full-curve
              x < x_o has O > Z SE(O) = Z s_D / sqrt(n(x)) (Z = overshoot.DEFAULT_Z, the analysis' test)
              and a full-curve x > x_o exists (the zero crossing is bracketed from above);
              err x_o = c_o SE(O) / slope at the full-curve points nearest x_o (their median n), c_o =
              err(x_o) sqrt(n_full) slope / s_D measured (the bootstrap error of R_o over the linear
              model's: O flattens near its zero, and the crossing is interpolated on the grid), held at
              that of the largest measured L with a crossing for another L; 1 where none was measured
    fixes     n for a target: samples.samples_for; for R_o's significance n = ceil((Z s_D / O(x_lo))^2),
              or the full-curve window down to x_o - Z s_D / (sqrt(n) slope) at the job's n (one step more)

Targets (TARGETS, a warning above them): x_c 0.01 and R_o 0.01 absolute (the cores' step), the height 0.1
relative (--refine's default), chi_dis at a crossing 0.3 relative.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.samples import samples_for, scaled_error
from ..model import stops

PACKAGED = Path(__file__).with_name("forecast.json")
TARGETS = {"R_c(L)": 0.01, "peak height": 0.1, "FWHM crossings": 0.3, "R_o(L)": 0.01}
FALLBACK_NU = 3.0
BOOTSTRAP = 200
NAN = float("nan")


@dataclass
class Measured:
    """What a result file says at one (D, L) (module docstring)."""

    dim: int
    L: int
    n_pk: float = NAN
    x_c: float = NAN
    x_c_err: float = NAN
    height: float = NAN
    height_err: float = NAN
    h_left: float = NAN  # x_c - x_left
    h_right: float = NAN  # x_right - x_c
    c_rc: float = NAN
    c_h: float = NAN
    c_chi: float = NAN
    n_full: float = NAN
    s_D: float = NAN
    slope: float = NAN
    x_o: float = NAN
    x_o_err: float = NAN
    x_o_from: str = ""  # 'crossing' or 'extrapolated descent'
    c_o: float = NAN  # err(x_o) / (s_D / sqrt(n_full) / slope): the bootstrap's over the linear model's
    x_o_cands: list = field(default_factory=list)  # (x_o, where from): the candidates a prediction checks

    @property
    def fwhm(self) -> float:
        return self.h_left + self.h_right


def _median(v: list[float]) -> float:
    v = [float(a) for a in v if math.isfinite(a)]
    return float(np.median(v)) if v else NAN


def measure(paths: list[str]) -> tuple[str, dict[tuple[int, int], Measured]]:
    """(variant, per (D, L) the Measured of the module docstring) from result files."""
    from ..analysis.pipeline import Options, analyze
    from ..analysis.reader import read_results

    camp = read_results(paths)
    a = analyze(camp, Options(bootstrap=BOOTSTRAP))
    out: dict[tuple[int, int], Measured] = {}
    for dr in a.dims:
        for lr in dr.Ls:
            m = Measured(dr.dim, lr.L)
            ps = lr.peaks["dn_max"]
            pk = ps.peak
            if math.isfinite(pk.x_c):
                m.x_c, m.x_c_err, m.height, m.height_err = pk.x_c, ps.x_c_err, pk.height, ps.height_err
                m.h_left, m.h_right = pk.x_c - pk.x_left, pk.x_right - pk.x_c
                inside = [p for p in lr.points if p.n_done >= 2 and pk.x_left <= p.x <= pk.x_right]
                if not inside:  # crossings undefined: the points with chi_dis above half the peak
                    inside = [p for p in lr.points if p.n_done >= 2 and p.obs["dn_max"].chi >= pk.height / 2]
                m.n_pk = _median([p.n_done for p in inside])
                m.c_chi = _median([p.obs["dn_max"].chi_err / p.obs["dn_max"].chi * math.sqrt(p.n_done)
                                   for p in inside if p.obs["dn_max"].chi > 0])
                m.c_rc = m.x_c_err * math.sqrt(m.n_pk) / m.fwhm if m.fwhm > 0 else NAN
                m.c_h = m.height_err / m.height * math.sqrt(m.n_pk) if m.height > 0 else NAN
            judged = [(p, o) for p, o in zip(lr.points, lr.overshoots, strict=True) if not o.reason]
            if len(judged) >= 2:
                x = np.array([p.x for p, _ in judged])
                amp = np.array([o.size for _, o in judged])  # O per judged point
                j0 = int(np.argmax(amp))
                j1 = next((j for j in range(j0 + 1, x.size) if amp[j] <= 0), x.size - 1)
                if j1 > j0:
                    slope = -float(np.polyfit(x[j0:j1 + 1], amp[j0:j1 + 1], 1)[0])
                    m.slope = slope if slope > 0 else NAN
                    m.s_D = _median([o.se * math.sqrt(p.n_done) for p, o in judged[j0:j1 + 1]])
                    m.n_full = _median([p.n_done for p, _ in judged])
                cr = lr.crossing
                if math.isfinite(cr.x_o):
                    m.x_o, m.x_o_err, m.x_o_from = cr.x_o, cr.err, "crossing"
                    m.c_o = m.x_o_err * m.slope * math.sqrt(m.n_full) / m.s_D
                elif math.isfinite(m.slope) and amp[j1] > 0:
                    m.x_o, m.x_o_from = float(x[j1] + amp[j1] / m.slope), "extrapolated descent"
            out[(dr.dim, lr.L)] = m
    return camp.variant, out


def save_table(path: str | Path, variant: str, table: dict[tuple[int, int], Measured], made_by: str) -> None:
    """The packaged table's JSON (forecast.json): the command that made it and one entry per (D, L)."""
    rows = [{k: (v if not (isinstance(v, float) and not math.isfinite(v)) else None)
             for k, v in asdict(m).items()} for _, m in sorted(table.items())]
    Path(path).write_text(json.dumps({"made_by": made_by, "variant": variant, "rows": rows}, indent=1) + "\n")


def packaged_variant(path: str | Path = PACKAGED) -> str:
    """The variant a saved table measured (its "variant" key: scripts/forecast_table.py writes the result
    files' own, jobs/forecast-2d.yaml and -3d.yaml for the packaged one)."""
    return str(json.loads(Path(path).read_text())["variant"])


def load_table(path: str | Path = PACKAGED) -> tuple[str, dict[tuple[int, int], Measured]]:
    """(made_by, table) of a saved table."""
    d = json.loads(Path(path).read_text())
    table = {}
    for r in d["rows"]:
        m = Measured(**{k: (NAN if v is None else v) for k, v in r.items()})
        table[(m.dim, m.L)] = m
    return d["made_by"], table


# ------------------------------------------------------------------------------------------- prediction


@dataclass
class Item:
    """One quantity at one (D, L) of the job."""

    dim: int
    L: int
    quantity: str
    n: float  # the job's samples per point it rests on
    value: float  # the predicted value (x_c, height rel = NaN, crossing x, x_o)
    error: float  # absolute (x_c, R_o) or relative (height, chi at a crossing); NaN: not measurable
    status: str  # 'ok', 'above target', 'not measurable', 'not served'
    note: str = ""
    fix: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in asdict(self).items()}


@dataclass
class Forecast:
    source: str
    rules: list[str] = field(default_factory=list)
    items: list[Item] = field(default_factory=list)

    @property
    def rule_lines(self) -> list[str]:
        """The extrapolation rules used, one line per (D, rule) with its L values."""
        by: dict[tuple[str, str], list[str]] = {}
        for r in self.rules:
            d, L, text = r.split("|", 2)
            by.setdefault((d, text), [])
            if L not in by[(d, text)]:
                by[(d, text)].append(L)
        return [f"{d} L = {', '.join(Ls)}: {text}" for (d, text), Ls in by.items()]

    @property
    def warnings(self) -> list[str]:
        return [f"{i.quantity} at {i.dim}D L = {i.L}: {i.note}" + (f"; {i.fix}" if i.fix else "")
                for i in self.items if i.status in ("above target", "not measurable")]


def _fit_exp(table: dict[tuple[int, int], Measured], dim: int, attr: str) -> float:
    """-d ln attr / d ln L over the measured L of dim (NaN with fewer than 2)."""
    pts = [(m.L, getattr(m, attr)) for (d, _), m in table.items()
           if d == dim and math.isfinite(getattr(m, attr)) and getattr(m, attr) > 0]
    if len(pts) < 2:
        return NAN
    L, v = np.array(pts, dtype=float).T
    return -float(np.polyfit(np.log(L), np.log(v), 1)[0])


def measured_at(table: dict[tuple[int, int], Measured], dim: int, L: int, paper_dim=None,
                packaged: dict | None = None, rules: list[str] | None = None) -> Measured | None:
    """The Measured that forecasts (dim, L) from `table` (measure's or load_table's), by the module
    docstring's rules; None when the table has nothing of dim. L's own peak values where the table
    measured its peak, else from L_top = the largest L of dim with a peak:

        x_c(L) = paper_dim.rc(L^D) (`paper_dim`: analysis.paper's PaperDim, the variant's paper), else
                 x_c(L_top)
        h(L)   = h(L_top) (L / L_top)^(-1/nu) x_c(L) / x_c(L_top)   (both half widths; nu the paper's,
                 else FALLBACK_NU); c_rc, c_h, c_chi = L_top's

    and L's own O values where it measured O, else from L_top = the largest L of dim with s_D:

        s_D(L) = s_D(L_top) (L / L_top)^(-a)    a fitted over the measured L (2 or more), else packaged[dim]
                                                (packaged_exponents of the packaged table), else a = 0
        slope(L) = slope(L_top) (L / L_top)^(-b)    b fitted likewise, else 0
        x_o(L) = the paper's R_o where it gives one, else x_o(L_top); x_o_cands both (the worse is kept)
        c_o    = that of the largest L with one

    Each extrapolation appends one line ("{D}D|{L}|rule") to `rules` when given (the forecast prints them)."""
    if rules is None:
        rules = []
    mine = [m for (d, _), m in table.items() if d == dim]
    if not mine:
        return None
    own = table.get((dim, L))
    with_peak = [m for m in mine if math.isfinite(m.x_c)]
    with_o = [m for m in mine if math.isfinite(m.s_D)]
    out = Measured(dim, L)
    if own is not None and math.isfinite(own.x_c):
        for k in ("x_c", "x_c_err", "height", "height_err", "h_left", "h_right", "c_rc", "c_h", "c_chi",
                  "n_pk"):
            setattr(out, k, getattr(own, k))
    elif with_peak:
        top = max(with_peak, key=lambda m: m.L)
        out.x_c = float(paper_dim.rc(L**dim)) if paper_dim is not None else top.x_c
        nu = paper_dim.nu.value if paper_dim is not None else FALLBACK_NU
        scale = (L / top.L) ** (-1 / nu) * out.x_c / top.x_c
        out.h_left, out.h_right = top.h_left * scale, top.h_right * scale
        out.c_rc, out.c_h, out.c_chi = top.c_rc, top.c_h, top.c_chi
        src = "the paper's R_c(N)" if paper_dim is not None else f"x_c of L = {top.L}"
        rules.append(f"{dim}D|{L}|x_c from {src}; crossings, c_rc, c_h, c_chi from L = {top.L} "
                     f"(half widths x (L/{top.L})^(-1/{nu:g}) x_c(L)/x_c({top.L}))")
    if own is not None and math.isfinite(own.s_D):
        out.s_D, out.slope, out.x_o, out.x_o_err, out.c_o = own.s_D, own.slope, own.x_o, own.x_o_err, own.c_o
        out.x_o_from = own.x_o_from
    elif with_o:
        top = max(with_o, key=lambda m: m.L)
        a = _fit_exp(table, dim, "s_D")
        a_from = f"fitted over the measured L ({a:.3g})"
        if not math.isfinite(a):
            a = (packaged or {}).get(dim, NAN)
            a_from = f"the packaged table's ({a:.3g})"
        b = _fit_exp(table, dim, "slope")
        b = 0.0 if not math.isfinite(b) else b
        out.s_D = top.s_D * (L / top.L) ** (-a) if math.isfinite(a) else top.s_D
        out.slope = top.slope * (L / top.L) ** (-b)
        with_c = [m for m in with_o if math.isfinite(m.c_o)]
        c_top = max(with_c, key=lambda m: m.L) if with_c else top
        out.c_o = c_top.c_o
        paper_ro = paper_dim.R_o.value if paper_dim is not None and paper_dim.R_o is not None else NAN
        out.x_o = paper_ro if math.isfinite(paper_ro) else top.x_o
        out.x_o_from = "the paper's R_o" if math.isfinite(paper_ro) else f"L = {top.L} ({top.x_o_from})"
        out.x_o_cands = [(v, w) for v, w in ((paper_ro, "the paper's R_o"),
                                             (top.x_o, f"R_o of L = {top.L}, {top.x_o_from}"))
                         if math.isfinite(v)]
        if len(out.x_o_cands) == 2:
            out.x_o_from += f" and L = {top.L}'s {top.x_o:.3g} (the worse of the two)"
        rules.append(f"{dim}D|{L}|s_D = s_D({top.L}) (L/{top.L})^-a, a {a_from}; |dO/dx| = "
                     f"slope({top.L}) (L/{top.L})^-{b:.3g}; c_o = {c_top.c_o:.3g} of L = {c_top.L}; "
                     f"x_o from {out.x_o_from}")
    if own is not None and math.isfinite(own.x_o) and not math.isfinite(out.x_o):
        out.x_o = own.x_o
    return out


def _step_of(xs: list[float], near: float) -> float:
    xs = sorted(xs)
    if len(xs) < 2:
        return NAN
    j = int(np.argmin([abs(x - near) for x in xs]))
    k = j + 1 if j + 1 < len(xs) else j - 1
    return abs(xs[k] - xs[j])


def format_number(v: float, digits: int = 3) -> str:
    """`v` in `digits` significant digits ("{v:.{digits}g}"); "—" (an em dash) where it is not finite:
    the forecast's tables' convention for a number they do not have (a count, an error)."""
    return f"{v:.{digits}g}" if math.isfinite(v) else "—"


def _peak_items(job, dim: int, L: int, pts: dict[float, int], m: Measured, ax: str) -> list[Item]:
    out: list[Item] = []
    if not math.isfinite(m.x_c):
        why = "no measured peak to forecast it from (the calibration file has no bracketed peak at this D)"
        return [Item(dim, L, q, NAN, NAN, NAN, "not measurable", why) for q in ("R_c(L)", "peak height")]
    xs = sorted(pts)
    lo, hi = m.x_c - m.h_left, m.x_c + m.h_right
    inside = [x for x in xs if lo <= x <= hi]
    if not inside or not (xs[0] < m.x_c < xs[-1]):
        why = (f"the peak is predicted at {ax} = {m.x_c:.3g} (half maximum {lo:.3g}..{hi:.3g}), the job's "
               f"{ax} values at this L span {xs[0]:.3g}..{xs[-1]:.3g}")
        fix = f"{ax} values across {lo:.3g}..{hi:.3g}"
        return [Item(dim, L, q, 0, m.x_c, NAN, "not measurable", why, fix) for q in ("R_c(L)", "peak height")]
    n = float(np.median([pts[x] for x in inside]))
    err_rc = m.c_rc * m.fwhm / math.sqrt(n)
    rel_h = m.c_h / math.sqrt(n)
    for q, err in (("R_c(L)", err_rc), ("peak height", rel_h)):
        target = TARGETS[q]
        it = Item(dim, L, q, n, m.x_c if q == "R_c(L)" else NAN, err, "ok")
        if not math.isfinite(err):
            it.status, it.note = "not measurable", "no error measured for it"
        elif err > target:
            need = samples_for(int(n), err, target)
            it.status = "above target"
            what = f"error {err:.2g}" if q == "R_c(L)" else f"relative error {err:.0%}"
            tgt = f"{target:g}" if q == "R_c(L)" else f"{target:.0%}"
            it.note = f"{what} with {n:.0f} samples per point (target {tgt})"
            it.fix = f"{need} samples per point around the peak give {tgt}"
        out.append(it)
    for side, xcr in (("left", lo), ("right", hi)):
        ok = xs[0] <= xcr <= xs[-1]
        near = min(xs, key=lambda x: abs(x - xcr))
        nn = pts[near]
        rel = m.c_chi / math.sqrt(nn)
        it = Item(dim, L, "FWHM crossings", nn, xcr, rel if ok else NAN, "ok", f"{side} at {ax} = {xcr:.3g}")
        if not ok:
            edge = xs[0] if side == "left" else xs[-1]
            it.status = "not measurable"
            it.note = (f"{side} half-maximum crossing predicted at {ax} = {xcr:.3g}, outside the job's "
                       f"{ax} values ({xs[0]:.3g}..{xs[-1]:.3g})")
            step = _step_of(xs, edge)
            it.fix = f"extend the scan {'below' if side == 'left' else 'above'} {edge:.3g} to {xcr:.3g}" + (
                f" (and {step:.2g} beyond)" if math.isfinite(step) else "")
        elif math.isfinite(rel) and rel > TARGETS["FWHM crossings"]:
            it.status = "above target"
            it.note = (f"{side} crossing at {ax} = {xcr:.3g}: chi_dis there to {rel:.0%} with {nn} samples "
                       f"(target {TARGETS['FWHM crossings']:.0%})")
            it.fix = f"{samples_for(nn, rel, TARGETS['FWHM crossings'])} samples at {ax} = {near:.3g}"
        out.append(it)
    return out


def _ro_one(dim: int, L: int, full: dict[float, int], m: Measured, ax: str, xo: float,
            label: str) -> list[Item]:
    if not full:
        return [Item(dim, L, "R_o(L)", 0, xo, NAN, "not served",
                     "no full curves (stop: gamma_max) at this L"),
                Item(dim, L, "stress-strain", 0, NAN, NAN, "not served", "no full curves at this L")]
    xs = sorted(full)
    n_all = float(np.median(list(full.values())))
    se_all = m.s_D / math.sqrt(n_all) if math.isfinite(m.s_D) else NAN
    ss = Item(dim, L, "stress-strain", n_all, NAN, se_all, "ok",
              f"{len(xs)} full-curve points in {xs[0]:.3g}..{xs[-1]:.3g}, SE of O "
              f"{format_number(se_all, 2)}")
    it = Item(dim, L, "R_o(L)", NAN, xo, NAN, "ok")
    if not (math.isfinite(xo) and math.isfinite(m.s_D) and math.isfinite(m.slope)):
        it.status, it.note = "not measurable", "no measured descent of O to forecast it from"
        return [it, ss]
    below = [x for x in xs if x < xo]
    above = [x for x in xs if x > xo]
    near = sorted(xs, key=lambda x: abs(x - xo))[:2]
    n_near = float(np.median([full[x] for x in near]))
    it.n = n_near
    c_o = m.c_o if math.isfinite(m.c_o) else 1.0
    err = c_o * m.s_D / math.sqrt(n_near) / m.slope
    step = _step_of(xs, xo)
    step = step if math.isfinite(step) else 0.02
    where = f"{len(xs)} full-curve points from {ax} = {xs[0]:.3g} to {xs[-1]:.3g}"
    if not above:
        it.status = "not measurable"
        it.note = (f"R_o predicted at {xo:.3g} ({label}), above the full-curve window "
                   f"({xs[0]:.3g}..{xs[-1]:.3g}): no zero crossing of O inside it")
        it.fix = f"full curves up to {ax} = {xo + 2 * step:.3g}"
        return [it, ss]
    sig = [x for x in below if m.slope * (xo - x) > 3.0 * m.s_D / math.sqrt(full[x])]
    x_need = xo - 3.0 * m.s_D / (math.sqrt(n_all) * m.slope) - step
    if not sig:
        it.status = "not measurable"
        if below:
            xl = below[0]
            o_lo = m.slope * (xo - xl)
            n_sig = int(math.ceil((3.0 * m.s_D / o_lo) ** 2))
            it.note = (f"R_o predicted at {xo:.3g} ({label}); O at the lowest full-curve {ax} = {xl:.3g} is "
                       f"{o_lo / (m.s_D / math.sqrt(full[xl])):.2g} SE with {full[xl]} samples, below the "
                       f"{3:g} SE the analysis needs")
            need = max(n_sig, samples_for(int(n_near), err, TARGETS["R_o(L)"]) or 0)
        else:
            it.note = (f"R_o predicted at {xo:.3g} ({label}), at or below the lowest full-curve {ax} = "
                       f"{xs[0]:.3g}: no point below it can show the overshoot")
            it.fix = f"full curves down to {ax} = {x_need:.3g} (error {err:.2g} with {n_all:.0f} samples)"
            return [it, ss]
        e_fix = scaled_error(err, n_near, max(need, n_near))
        it.fix = (f"{need} samples per full-curve point (error {e_fix:.2g}), or full curves down to {ax} = "
                  f"{x_need:.3g} (error {err:.2g})")
        return [it, ss]
    it.error = err
    if err > TARGETS["R_o(L)"]:
        need = samples_for(int(n_near), err, TARGETS["R_o(L)"])
        it.status = "above target"
        it.note = f"error {err:.2g} with {n_near:.0f} samples, {where}"
        it.fix = f"{need} samples per full-curve point near {xo:.3g} give {TARGETS['R_o(L)']:g}"
    else:
        it.note = where
    return [it, ss]


_RANK = {"not measurable": 0, "above target": 1, "ok": 2, "not served": 3}


def _ro_items(dim: int, L: int, full: dict[float, int], m: Measured, ax: str) -> list[Item]:
    """R_o(L) and the stress-strain curves at every candidate R_o (m.x_o_cands: the paper's and this
    engine's measured one where they differ), the worst kept: the job must measure R_o wherever it is."""
    cands = m.x_o_cands or [(m.x_o, m.x_o_from or "measured")]
    outs = [_ro_one(dim, L, full, m, ax, xo, label) for xo, label in cands]
    return min(outs, key=lambda o: (_RANK[o[0].status], -(o[0].error if math.isfinite(o[0].error) else 0)))


def forecast(job, source: str, table: dict[tuple[int, int], Measured], paper_dims: dict | None = None,
             packaged_a: dict[int, float] | None = None) -> Forecast:
    """The forecast of the module docstring for every (D, L) of `job`, from `table` (a pilot's
    measurements or the packaged ones)."""
    from ..model import variants

    decl = variants.get(job.variant)
    ax = decl.axis_name
    fc = Forecast(source)
    members = job.members()
    for dim, L in sorted({(d, L) for d, L, _ in members}):
        pts = {decl.axis_of(v): n for (d, LL, v), n in members.items() if d == dim and LL == L}
        full = {decl.axis_of(v): n for (d, LL, v), n in members.items()
                if d == dim and LL == L and stops.get(job.member_stop(d, LL, v)).full_curves}
        pd = (paper_dims or {}).get(dim)
        m = measured_at(table, dim, L, pd, packaged_a, fc.rules)
        if m is None:
            fc.items.append(Item(dim, L, "all", NAN, NAN, NAN, "not measurable",
                                 f"the calibration has no {dim}D measurement"))
            continue
        fc.items += _peak_items(job, dim, L, pts, m, ax)
        fc.items += _ro_items(dim, L, full, m, ax)
    return fc


def packaged_exponents(table: dict[tuple[int, int], Measured]) -> dict[int, float]:
    """a of s_D ~ L^-a per D of the packaged table (a pilot with one L falls back on it)."""
    return {d: _fit_exp(table, d, "s_D") for d in sorted({d for d, _ in table})}


def forecast_for(job, calibrate: list[str] | None = None) -> Forecast:
    """The plan's forecast: from the result files `calibrate` where they measure the job's variant and
    dimensions, else from the packaged table (hpcepm/plan/forecast.json), with the source said."""
    from ..analysis import paper

    pap = paper.for_variant(job.variant)
    pdims = pap.dims if pap is not None else {}
    made_by, packaged = load_table()
    a_pack = packaged_exponents(packaged)
    dims = {d for d, _, _ in job.members()}
    if calibrate:
        from ..analysis.reader import ResultFileError
        from .costmodel import CalibrationError

        try:
            variant, table = measure(list(calibrate))
        except ResultFileError as e:
            raise CalibrationError(f"--calibrate: {e}") from None
        table = {k: m for k, m in table.items() if k[0] in dims}
        if variant == job.variant and table:
            Ls = ", ".join(f"{d}D {L}" for d, L in sorted(table))
            return forecast(job, f"pilot {' '.join(calibrate)} (measured at {Ls}), errors scaled by "
                                 "sqrt(n_pilot / n_job)", table, pdims, a_pack)
    why = ""
    if calibrate:
        why = (f"{' '.join(calibrate)} measures no {'/'.join(f'{d}D' for d in sorted(dims))} "
               f"{job.variant} peak: ")
    if job.variant != (pv := packaged_variant()):
        return Forecast(f"{why}none: the packaged measurements are of the {pv} variant, not "
                        f"{job.variant}; give a pilot of this variant with --calibrate FILE.h5")
    src = (f"{why}packaged measurements (hpcepm/plan/forecast.json, {made_by}), extrapolated in L by the "
           "rules below; a pilot's --calibrate FILE replaces them")
    return forecast(job, src, packaged, pdims, a_pack)


def format_forecast(fc: Forecast) -> str:
    """The compact table per (D, L) of the plan's text."""
    if not fc.items:
        return f"error forecast ({fc.source})"
    out = [f"error forecast ({fc.source}):",
           f"{'D':>2} {'L':>5}  {'quantity':<15} {'n':>6} {'value':>7} {'error':>8}  status"]
    for i in fc.items:
        err = (f"{i.error:.0%}" if i.quantity in ("peak height", "FWHM crossings") and math.isfinite(i.error)
               else format_number(i.error, 2))
        out.append(f"{i.dim:>2} {i.L:>5}  {i.quantity:<15} {format_number(i.n, 4):>6} "
                   f"{format_number(i.value):>7} {err:>8}  "
                   f"{i.status}" + (f" ({i.note})" if i.note and i.status == "ok" else ""))
    for r in fc.rule_lines:
        out.append(f"  rule: {r}")
    return "\n".join(out)


def forecast_json(fc: Forecast) -> dict[str, Any]:
    return {"source": fc.source, "rules": fc.rule_lines, "targets": TARGETS,
            "items": [i.as_dict() for i in fc.items], "warnings": fc.warnings}
