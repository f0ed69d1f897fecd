"""`--refine`: extend a job so that its R values and samples sit where the chi_dis(Delta n_max) peak is.

Rules (docs/PLANNING.md, "Adaptive R windows"; each pinned by tests/test_refine.py), with x = R (1/M for
random_thresholds, whose values are then M = 1/x) and chi = chi_dis(Delta n_max) of hpcepm.analysis:

    scanned L, peak bracketed   x_c, FWHM and their bootstrap errors (analysis.peaks); window
                                x_c -+ (1.5 FWHM + 2 err(x_c)), grid step h = the {1, 2, 2.5, 5} x 10^k
                                nearest to FWHM / 6 (in ratio), values k h inside the window (existing values
                                within h/2 of a grid value stand for it)
    scanned L, not bracketed    chi still rising at an edge (or not falling below half on a side): that
                                side is extended first, by EXTEND_STEPS steps of the scan's spacing there
                                (R stays > 0), and the plan says so; the other side keeps its window
    L not scanned yet           x_c(N) from the fit x_c = x_inf - A N^-b (3+ bracketed L; with 2, linear in
                                ln N) where it constrains x_c(N) (windows.py: 4+ L, b inside its bounds,
                                x_inf and the 2-sigma band in the valid range and narrower than the next
                                rule's window), FWHM ~ N^s, window widened by 2 sigma of both, step about
                                FWHM / 9; otherwise ("not extrapolated") the largest bracketed L's window
                                widened by its x_c error and the drift of x_c across L, at its step
    every window                clamped to the variant's valid range (Variant.axis_range); more than
                                windows.MAX_VALUES_PER_L grid values at one L (counted before any value
                                is listed): that L is not refined (its tasks kept as they are, a `Capped`
                                line naming the L, its window, the count and the fix), the others are;
                                RefineError (exit 2, nothing written) only when every L with a window is
                                capped
    samples                     Var(height) = sum_j w_j^2 chi_j^2 g_j / n_j, w_j the weights of the
                                least-squares parabola through the points with chi >= 0.8 max (at least 3)
                                evaluated at x_c, g_j = n_j (err chi_j / chi_j)^2 measured (median of the L,
                                or of all L, where a point has no data yet); samples are added greedily where
                                they lower sum_L max(Var_L / height_L^2, E^2) most per core-hour (the
                                planner's cost),
                                until every L reaches the target E (--target-error, default 0.1) or the next
                                step would exceed --budget; every point of the window gets at least
                                WING_FRACTION of the largest count at the peak (the wings, for the FWHM and
                                the collapse), new points at least MIN_SAMPLES; no count ever goes down
    per quantity                with `targets` (--target-error rc=,height=,fwhm=,ro=, the CLI's default):
                                the allocation above aims at targets['height'], then plan/sizing.py sizes
                                every quantity by the error forecast, keeps the paper's lower count unless
                                the forecast says fewer suffice, and extends the full curves to bracket
                                R_o(L) (its docstring); a single number E: the allocation alone
The new job keeps the model part (same hash: the same result file grows), every task of the old job, and
writes each (D, L, sample count) group as an explicit R list.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..model import variants
from .windows import (
    BOOTSTRAP,
    MAX_VALUES_PER_L,
    NOT_EXTRAPOLATED,
    LWindow,
    _measured,
    _predicted_window,
    _scan_window,
    analyze_peaks,
    clamp_window,
    grid_count,
    grid_values,
    parabola_weights,
)

DEFAULT_TARGET = 0.1
WING_FRACTION = 0.25
MIN_SAMPLES = 10
PEAK_WINDOW = 0.8  # analysis.peaks.PEAK_WINDOW


def fmt_value(v: float, e: float | None = None) -> str:
    """`v` (with its error `e`) in 4 significant digits; '-' when not finite."""
    if not math.isfinite(v):
        return "-"
    return f"{v:.4g}" + (f" +- {e:.2g}" if e is not None and math.isfinite(e) else "")


class RefineError(InputError):
    """Results that cannot refine this job (another job, no data): exit 2."""


@dataclass
class PointPlan:
    dim: int
    L: int
    x: float  # control value (R, or 1/M)
    value: float  # the job value (R, or M)
    n_old: int
    n_new: int
    shape: float  # chi / height (measured, interpolated or Lorentzian)
    g: float
    cost_h: float  # core-hours per sample
    peak: bool  # in the height window
    weight: float = 0.0


def _lorentz(x: np.ndarray, xc: float, fwhm: float) -> np.ndarray:
    u = 2.0 * (x - xc) / fwhm
    return 1.0 / (1.0 + u * u)


def rel_var(pp: list[PointPlan], n: dict[int, int] | None = None) -> float:
    """Var(height) / height^2 of one L: sum_j w_j^2 shape_j^2 g_j / n_j over its peak points."""
    tot = 0.0
    for i, p in enumerate(pp):
        if p.peak and p.weight != 0.0:
            nj = (n or {}).get(i, p.n_new)
            tot += p.weight**2 * p.shape**2 * p.g / max(nj, 1)
    return tot


def _floors(pp: list[PointPlan]) -> None:
    """Every point of the window: at least WING_FRACTION of the largest count at the peak."""
    top = max((p.n_new for p in pp if p.peak), default=0)
    for p in pp:
        p.n_new = max(p.n_new, math.ceil(WING_FRACTION * top))


def allocate(groups: dict[tuple[int, int], list[PointPlan]], target: float, budget_h: float | None) -> float:
    """The greedy allocation of the module docstring (in place); returns the added core-hours."""

    def added_cost() -> float:
        return sum((p.n_new - p.n_old) * p.cost_h for pp in groups.values() for p in pp)

    for pp in groups.values():
        for p in pp:
            if p.n_old == 0:
                p.n_new = max(p.n_new, MIN_SAMPLES)
        _floors(pp)
    spent = added_cost()
    if budget_h is not None and spent > budget_h:
        return spent  # the floors alone exceed the budget: reported by the caller
    target2 = target * target
    for _ in range(100000):
        best = None
        for key, pp in groups.items():
            v = rel_var(pp)
            if v <= target2:
                continue
            for i, p in enumerate(pp):
                if not p.peak or p.weight == 0.0:
                    continue
                step = max(1, math.ceil(0.05 * p.n_new))
                v2 = rel_var(pp, {i: p.n_new + step})
                gain = max(v, target2) - max(v2, target2)
                # cost of the step, with the wing floors it drags along
                old = [q.n_new for q in pp]
                p.n_new += step
                _floors(pp)
                dc = sum((q.n_new - o) * q.cost_h for q, o in zip(pp, old, strict=True))
                for q, o in zip(pp, old, strict=True):
                    q.n_new = o
                ratio = gain / max(dc, 1e-12)
                if best is None or ratio > best[0]:
                    best = (ratio, key, i, step, dc)
        if best is None:
            break
        _, key, i, step, dc = best
        if budget_h is not None and spent + dc > budget_h:
            break
        groups[key][i].n_new += step
        _floors(groups[key])
        spent = added_cost()
    return spent


# ---------------------------------------------------------------------------------------------- the job


@dataclass
class Capped:
    """An L whose window holds more grid values than the cap: not refined, its tasks kept as they are."""

    dim: int
    L: int
    status: str  # the window's rule (windows.py)
    lo: float
    hi: float
    step: float
    count: int  # grid values in lo..hi at step
    cap: int
    axis: str  # "R" (or "1/M")
    why: str = ""  # the window's own messages

    def describe(self) -> str:
        """The L, its window and the count against the cap."""
        return (f"D={self.dim} L={self.L}: the {self.status} window {self.lo:.4g}..{self.hi:.4g} at step "
                f"{self.step:g} holds {self.count} {self.axis} values, more than the cap of {self.cap} per L")

    def fix(self) -> str:
        """What makes the window narrow enough: a scanned L's window is its peak's error; an L not
        scanned gets the scanned L's window widened by their spread (windows.py)."""
        if self.status in ("predicted", NOT_EXTRAPOLATED):
            return ("scan this L coarsely first, or add samples or L values to the scan its window is "
                    "predicted from, and refine again")
        return "add samples at this L (its peak's error sets the window) and refine again"

    def line(self) -> str:
        """One line naming the L, the window, the count and the fix (the window's reasons last)."""
        return (f"{self.describe()}: not refined, its tasks kept as they are; {self.fix()}"
                + (f" (window: {self.why})" if self.why else ""))

    def as_dict(self) -> dict:
        return {"dim": self.dim, "L": self.L, "status": self.status, "lo": self.lo, "hi": self.hi,
                "step": self.step, "count": self.count, "cap": self.cap, "message": self.line()}


@dataclass
class Refinement:
    windows: list[LWindow]
    points: dict[tuple[int, int], list[PointPlan]]
    members: dict[tuple[int, int, float], int]
    added: dict[tuple[int, int, float], int]
    added_core_h: float
    budget_h: float | None
    target: float
    notes: list[str]
    targets: dict[str, float] | None = None  # per quantity (sizing.py); None: the height's `target` alone
    base: Any = None  # the job whose ensembles give each member its stop rule (sizing's full-curve values)
    quantities: list = field(default_factory=list)  # sizing.QuantityPlan per (D, L, quantity)
    forecast_source: str = ""
    capped: list[Capped] = field(default_factory=list)  # L not refined: window over the cap per L


def refine(
    job,
    result_files: list[str],
    model,
    target: float = DEFAULT_TARGET,
    budget_h: float | None = None,
    bootstrap: int = BOOTSTRAP,
    targets: dict[str, float] | None = None,
) -> Refinement:
    """The refinement of the module docstring (nothing written). With `targets` (per quantity,
    sizing.QUANTITIES) the greedy allocation aims at targets['height'] and the forecast pass of
    plan/sizing.py then sizes every quantity and brackets R_o(L); without, `target` alone (the old rule)."""
    if targets is not None:
        target = targets.get("height", target)
    from ..analysis.reader import ResultFileError, read_results
    from ..analysis.stats import point_table

    try:
        camp = read_results(result_files)
    except ResultFileError as e:
        raise RefineError(str(e)) from None
    if camp.job_hash not in job.same_dynamics_hashes():  # an all-eager pilot feeds a job with lazy L
        raise RefineError(
            f"{result_files[0]}: results of another job (job_hash {camp.job_hash[:12]}... != "
            f"{job.model_hash()[:12]}... of {job.source or job.name}): refine the job that wrote them"
        )
    decl = variants.get(job.variant)
    pts = point_table(camp, bootstrap=bootstrap, seed=0)
    peaks = analyze_peaks(pts)
    members = job.members()
    notes: list[str] = []
    job_L = sorted({(d, L) for d, L, _ in members})
    # Every measured L (the job's or not: a pilot may have run smaller ones) informs the fits across L;
    # only the job's own L get new points.
    scanned: dict[tuple[int, int], LWindow] = {}
    for key, (x, chi, _, ps) in sorted(peaks.items()):
        if x.size >= 3:
            scanned[key] = _scan_window(*key, x, chi, ps)
    windows = {k: w for k, w in scanned.items() if k in job_L}
    for key in job_L:
        if key in windows:
            continue
        br = [w for k, w in scanned.items() if k[0] == key[0] and w.status == "bracketed"]
        if not br:
            notes.append(
                f"D={key[0]} L={key[1]}: not scanned and no bracketed peak at another L to predict "
                "its window from: left as it is"
            )
            continue
        windows[key] = _predicted_window(*key, br, decl.axis_range)
    capped: list[Capped] = []
    for key, w in sorted(windows.items()):
        clamp_window(w, decl.axis_range, decl.axis_name)
        n = grid_count(w.lo, w.hi, w.step)
        if n > MAX_VALUES_PER_L:  # this L is left as it is; the others are refined
            capped.append(Capped(key[0], key[1], w.status, w.lo, w.hi, w.step, n, MAX_VALUES_PER_L,
                                 decl.axis_name, "; ".join(w.messages)))
            del windows[key]
    if capped and not windows:
        fixes = list(dict.fromkeys(c.fix() for c in capped))
        raise RefineError(
            "no L can be refined, nothing written: " + "; ".join(c.describe() for c in capped)
            + ": the results do not locate the peak well enough; " + "; or ".join(fixes)
        )
    # measured g = n (err chi / chi)^2
    meas = _measured(pts)
    g_all = [
        p.n_done * (p.obs["dn_max"].chi_err / p.obs["dn_max"].chi) ** 2
        for v in meas.values()
        for p in v
        if p.obs["dn_max"].chi > 0 and math.isfinite(p.obs["dn_max"].chi_err)
    ]
    g_default = float(np.median(g_all)) if g_all else 2.0
    groups: dict[tuple[int, int], list[PointPlan]] = {}
    threads = int(job.threads)
    for key, w in sorted(windows.items()):
        dim, L = key
        existing_vals = sorted(v for d, LL, v in members if d == dim and LL == L)
        existing_x = [decl.axis_of(v) for v in existing_vals]
        new_x = grid_values(w.lo, w.hi, w.step, existing_x)
        w.new_x = new_x
        xs_all = sorted(set(existing_x) | set(new_x))
        mp = {p.x: p for p in meas.get(key, [])}
        g_L = [
            mp[x].n_done * (mp[x].obs["dn_max"].chi_err / mp[x].obs["dn_max"].chi) ** 2
            for x in mp
            if mp[x].obs["dn_max"].chi > 0 and math.isfinite(mp[x].obs["dn_max"].chi_err)
        ]
        g_med = float(np.median(g_L)) if g_L else g_default
        height = w.height if math.isfinite(w.height) and w.height > 0 else None
        mx = np.array(sorted(mp))
        mchi = np.array([mp[x].obs["dn_max"].chi for x in mx]) if mx.size else np.zeros(0)
        pp = []
        for x in xs_all:
            v = decl.value_of(x)
            n_old = _member_near(members, dim, L, v)  # within 1e-9: 1/x of an M value need not be exact
            if x in mp and height:
                shape = mp[x].obs["dn_max"].chi / height
                gj = (
                    mp[x].n_done * (mp[x].obs["dn_max"].chi_err / mp[x].obs["dn_max"].chi) ** 2
                    if mp[x].obs["dn_max"].chi > 0
                    else g_med
                )
            elif height and mx.size >= 2 and mx[0] <= x <= mx[-1]:
                shape, gj = float(np.interp(x, mx, mchi)) / height, g_med
            elif math.isfinite(w.x_c) and math.isfinite(w.fwhm):
                shape, gj = float(_lorentz(np.array([x]), w.x_c, w.fwhm)[0]), g_med
            else:
                shape, gj = 0.5, g_med
            pr = model.predict(dim, L, v, job.gamma_max, threads, 1, job.variant,
                               job.member_stop(dim, L, float(v)), job.precision)
            pp.append(PointPlan(dim, L, x, v, n_old, n_old, shape, gj, pr.seconds * threads / 3600, False))
        if math.isfinite(w.x_c) and w.status in ("bracketed", "predicted", NOT_EXTRAPOLATED):
            _mark_peak(pp, w.x_c)
        else:  # no peak to resolve yet: new points get the scan's typical count, for the next round
            typical = int(np.median([p.n_old for p in pp if p.n_old > 0])) if any(p.n_old for p in pp) else 0
            for p in pp:
                if p.n_old == 0:
                    p.n_new = max(MIN_SAMPLES, typical)
        groups[key] = pp
    spent = allocate(groups, target, budget_h)
    if budget_h is not None and spent > budget_h:
        notes.append(
            f"the minimum samples of the new points already cost {spent:.3g} core-hours, more than "
            f"--budget {budget_h:g}: they are kept (the peak would not be resolved otherwise)"
        )
    new_members = dict(members)
    added = {}
    for pp in groups.values():
        for p in pp:
            k = (p.dim, p.L, p.value)
            kk = _existing_key(members, k)
            if p.n_new > p.n_old:
                new_members[kk] = p.n_new
                added[kk] = p.n_new - p.n_old
    for key, w in sorted(scanned.items()):
        if key not in job_L:
            notes.append(
                f"D={key[0]} L={key[1]} (in the results, not in the job): {w.status}, x_c "
                f"{fmt_value(w.x_c, w.x_c_err)}, FWHM {fmt_value(w.fwhm, w.fwhm_err)}: used for the fits "
                "across L"
            )
    r = Refinement(list(windows.values()), groups, new_members, added, spent, budget_h, target, notes,
                   capped=capped)
    if targets is not None:
        _size_by_forecast(r, job, model, result_files, targets, windows)
    return r


def _size_by_forecast(r: Refinement, job, model, result_files, targets, windows) -> None:
    """plan/sizing.py's pass on r (in place): members, added, cost, notes, window messages."""
    from .sizing import size

    threads = int(job.threads)

    def cost_h(dim: int, L: int, v: float, stop: str) -> float:
        pr = model.predict(dim, L, v, job.gamma_max, threads, 1, job.variant, stop, job.precision)
        return pr.seconds * threads / 3600

    left = None if r.budget_h is None else max(r.budget_h - r.added_core_h, 0.0)
    xs = {k: [p.x for p in pp] for k, pp in r.points.items()}
    sz = size(job, r.members, sorted(windows), targets, result_files, cost_h, left, xs)
    old = job.members()
    r.members = sz.members
    r.added = {}
    for k, n in sz.members.items():
        kk = _existing_key(old, k)
        if n > old.get(kk, 0):
            r.added[kk] = n - old.get(kk, 0)
    r.added_core_h = sum(
        n * cost_h(k[0], k[1], k[2], sz.base.member_stop(k[0], k[1], k[2])) for k, n in r.added.items())
    r.targets, r.base, r.quantities, r.forecast_source = dict(targets), sz.base, sz.plans, sz.source
    r.notes += sz.notes
    for w in r.windows:
        w.messages += sz.messages.get((w.dim, w.L), [])
        w.ro_new_x = sz.ro_new.get((w.dim, w.L), [])


def _member_near(members, dim, L, v) -> int:
    for (d, LL, vv), n in members.items():
        if d == dim and LL == L and abs(vv - v) <= 1e-9 * max(1.0, abs(v)):
            return n
    return 0


def _existing_key(members, k):
    for kk in members:
        if kk[0] == k[0] and kk[1] == k[1] and abs(kk[2] - k[2]) <= 1e-9 * max(1.0, abs(k[2])):
            return kk
    return k


def _mark_peak(pp: list[PointPlan], xc: float) -> None:
    """The height window (chi >= 0.8 max, contiguous around the point nearest x_c, at least 3 points)
    and the parabola weights of its points."""
    xs = np.array([p.x for p in pp])
    j = int(np.argmin(np.abs(xs - xc)))
    top = pp[j].shape
    lo = hi = j
    while lo > 0 and pp[lo - 1].shape >= PEAK_WINDOW * top:
        lo -= 1
    while hi < len(pp) - 1 and pp[hi + 1].shape >= PEAK_WINDOW * top:
        hi += 1
    while hi - lo < 2 and (lo > 0 or hi < len(pp) - 1):
        if lo > 0 and (hi == len(pp) - 1 or abs(xs[lo - 1] - xc) <= abs(xs[hi + 1] - xc)):
            lo -= 1
        else:
            hi += 1
    if hi - lo < 2:
        return
    w = parabola_weights(xs[lo : hi + 1], xc)
    for i, wi in zip(range(lo, hi + 1), w, strict=True):
        pp[i].peak = True
        pp[i].weight = float(wi)


# ------------------------------------------------------------------------------------------ the new jobs


def refined_job(job, r: Refinement, path: str | Path, header: str = ""):
    """The refined job (r.members), built in memory as the job file at `path` (Job.with_members). It must
    keep the model part (same hash), the output and every task of `job`: RefineError otherwise (a bug
    here must not write a job that would start another file or drop tasks)."""
    from ..job import JobError

    base = r.base if r.base is not None else job
    try:
        new = base.with_members(r.members, path, header)
    except JobError as e:  # pragma: no cover - the members come from the job and the checked grid
        raise RefineError(f"internal error: the refined job does not validate ({e})") from None
    if new.model_hash() != job.model_hash() or Path(new.output) != Path(job.output):
        raise RefineError("internal error: the refined job changed the model part or the output")
    if not {t.key_str for t in job.tasks()} <= {t.key_str for t in new.tasks()}:
        raise RefineError("internal error: the refined job lost tasks of the original")
    return new


def added_job(job, r: Refinement):
    """A job of the added tasks only (for the planner): same model part, samples = the added counts;
    None when nothing is added. Never written (its path only places the output)."""
    if not r.added:
        return None
    base = r.base if r.base is not None else job
    return base.with_members(r.added, Path(job.output).parent / "added-tasks.yaml", "added tasks only")


def format_refinement(r: Refinement, job) -> str:
    """What --refine found and added, per L (printed before the plan of the added tasks)."""
    xn = variants.get(job.variant).axis_name
    what = (f"target relative error of the chi_dis(dn_max) peak height {r.target:g}" if r.targets is None
            else "targets per quantity " + ", ".join(f"{k}={v:g}" for k, v in r.targets.items()))
    lines = [f"refinement of job {job.name!r}: {what}"
             + (f", budget {r.budget_h:g} core-hours" if r.budget_h is not None else "")]
    old = job.members()
    for w in sorted(r.windows, key=lambda w: (w.dim, w.L)):
        pp = r.points.get((w.dim, w.L), [])
        err_after = math.sqrt(rel_var(pp)) if any(p.peak for p in pp) else float("nan")
        # the counts of the plan below, from the members written: a value gets tasks when it is new or its
        # count grows (wing floors, the forecast's sizing)
        grown = sorted(k for k in r.added if (k[0], k[1]) == (w.dim, w.L))
        added = sum(r.added[k] for k in grown)
        n_new = sum(1 for k in grown if k not in old)
        peak_n = sorted({r.members[_existing_key(r.members, (p.dim, p.L, p.value))] for p in pp if p.peak})
        lines.append(
            f"D={w.dim} L={w.L}: {w.status}; {xn}_c {fmt_value(w.x_c, w.x_c_err)}, "
            f"FWHM {fmt_value(w.fwhm, w.fwhm_err)}, height rel. error now {fmt_value(w.height_rel_err)} "
            f"-> predicted {fmt_value(err_after)}"
        )
        vals = [k[2] for k in grown]
        lines.append(
            f"  window {w.lo:.4g}..{w.hi:.4g}, step {w.step:g}: {len(grown)} {xn} value(s) get tasks"
            + (f" ({vals[0]:g}..{vals[-1]:g})" if vals else "")
            + f": {n_new} new, {len(grown) - n_new} existing with more samples; samples at the peak "
            f"{peak_n if peak_n else '-'}; {added} task(s) added"
        )
        for m in w.messages:
            lines.append(f"  {m}")
    lines += [c.line() for c in r.capped]
    if r.targets is not None:
        from .sizing import format_sizing

        lines += format_sizing(r.quantities, r.forecast_source, r.targets)
    for n in r.notes:
        lines.append(f"note: {n}")
    lines.append(
        f"added: {sum(r.added.values())} tasks, predicted {r.added_core_h:.4g} core-hours "
        "(one worker per node; the plan below)"
    )
    return "\n".join(lines)


WINDOW_KEYS = ("dim", "L", "status", "x_c", "x_c_err", "fwhm", "fwhm_err", "height", "height_rel_err", "lo",
               "hi", "step", "new_x", "ro_new_x", "messages")


def refinement_json(r: Refinement) -> dict:
    """The windows, samples and notes of a refinement as plain JSON values (non-finite floats kept)."""
    return {
        "added_tasks": sum(r.added.values()),
        "added_core_hours": r.added_core_h,
        "windows": [{k: getattr(w, k) for k in WINDOW_KEYS} for w in r.windows],
        "samples": [
            {"dim": p.dim, "L": p.L, "x": p.x, "value": p.value, "n_old": p.n_old,
             "n_new": r.members[_existing_key(r.members, (p.dim, p.L, p.value))], "peak": p.peak}
            for pp in r.points.values()
            for p in pp
        ],
        "added": [{"dim": k[0], "L": k[1], "value": k[2], "n_added": n} for k, n in sorted(r.added.items())],
        "capped": [c.as_dict() for c in r.capped],
        "notes": r.notes,
        "targets": r.targets,
        "forecast_source": r.forecast_source,
        "quantities": [q.as_dict() for q in r.quantities],
    }
