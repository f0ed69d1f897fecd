"""`--refine`'s second pass: samples sized by the error forecast (plan/forecast.py) for every quantity the job
serves, and full-curve windows that bracket R_o(L).

Targets (`--target-error rc=E,height=E,fwhm=E,ro=E`; a quantity not named keeps its default):

    rc       R_c(L), absolute in x      default 0.01   forecast.TARGETS: the cores' R step (0.01), the
    ro       R_o(L), absolute in x      default 0.01   resolution of the paper's R_c(N) and R_o figures
    height   peak height, relative      default 0.1    the scatter of the paper's chi_dis peaks (and
                                                       --refine's single-number default since 0.1)
    fwhm     chi_dis at a half-maximum  default 0.3    the collapse's tails (the paper's collapse figure)
             crossing, relative
A single number E keeps its old meaning: the relative error of the peak height for the greedy allocation
(refine.allocate) alone, no forecast pass (the result of earlier versions, bitwise).

Rules, per (D, L) of the refined job, with the forecast's Measured m (forecast.measured_at: the pilot's own
L, or extrapolated from its largest L) and the job's full-curve points (stop: gamma_max) at L:

    R_o window   x_o^k the forecast's candidates (the paper's R_o and this engine's), err = c_o s_D /
                 (sqrt(n_full) slope), margin = RO_MARGIN_STEPS full-curve steps; the full-curve points must
                 cover [min x_o^k - err - max(margin, Z s_D / (sqrt(n_full) slope)),
                         max x_o^k + err + margin]
                 (below x_o, O must exceed Z SE at the lowest point: the analysis' test). Missing values
                 are added at the full-curve step from the current edge outwards, full curves, n_full
                 samples each (below the edge, where a stopped value sits at that step: halfway between
                 it and the next value above, so the stopped core keeps its values), until the lowest
                 added lies below the bound; clamped to the variant's valid range (Variant.axis_range);
                 a stopped value with no room beside it is said (it cannot judge O); more than
                 windows.MAX_VALUES_PER_L values at L: not extended, said with the count it would need
    samples      per quantity with a target: n = samples.samples_for(n_job, err_forecast, target) on its
                 points (R_c, height: the job's x inside the predicted half-maximum crossings; a
                 crossing: the x nearest it; R_o: the full-curve x nearest each candidate and those
                 between); counts only go up; a raise that would take the added core-hours over --budget
                 is not made (why: budget)
    paper floor  at an L the paper ran (analysis/paper.py, PaperDim.sample_counts), every stopped point of
                 the refined window gets at least the paper's lower count, unless the forecast with the
                 chosen counts says every targeted quantity at that L meets its target (then: "below the
                 paper's lower count: the forecast says it suffices")
The forecast is then made again on the final job: its errors are what the printout and --json report.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.overshoot import DEFAULT_Z
from ..analysis.samples import samples_for
from ..errors import InputError
from ..model import stops, variants
from . import forecast as fcast
from .windows import MAX_VALUES_PER_L

QUANTITIES = {"rc": "R_c(L)", "height": "peak height", "fwhm": "FWHM crossings", "ro": "R_o(L)"}
DEFAULT_TARGETS = {k: fcast.TARGETS[q] for k, q in QUANTITIES.items()}
RO_MARGIN_STEPS = 2
SIZING_ROUNDS = 3  # raise, re-forecast: the medians the forecast takes settle in one or two rounds


class TargetError(InputError):
    """A --target-error that is neither a number nor QUANTITY=E,...: exit 2."""


def parse_targets(text: str) -> float | dict[str, float]:
    """--target-error: 'E' (a float in (0, 1): the peak height's, the old meaning) or 'q=E,...' with q in
    QUANTITIES (a dict of every quantity, the unnamed at DEFAULT_TARGETS)."""
    text = text.strip()
    if "=" not in text:
        try:
            v = float(text)
        except ValueError:
            raise TargetError(f"--target-error {text!r}: give a number or "
                              f"{','.join(f'{k}=E' for k in QUANTITIES)}") from None
        if not (math.isfinite(v) and 0 < v < 1):
            raise TargetError(f"--target-error must be a relative error in (0, 1), got {v}")
        return v
    out = dict(DEFAULT_TARGETS)
    for part in text.split(","):
        k, _, v = part.partition("=")
        k = k.strip()
        if k not in QUANTITIES:
            raise TargetError(f"--target-error: unknown quantity {k!r} (known: {', '.join(QUANTITIES)})")
        try:
            e = float(v)
        except ValueError:
            raise TargetError(f"--target-error {k}={v!r}: not a number") from None
        if not (math.isfinite(e) and e > 0):
            raise TargetError(f"--target-error {k}={v}: must be a positive number")
        out[k] = e
    return out


@dataclass
class QuantityPlan:
    """One quantity at one (D, L): its target, the forecast before and after, the samples and why."""

    dim: int
    L: int
    quantity: str
    target: float
    error_before: float
    error_after: float
    n_before: float
    n_after: float
    status: str  # the final forecast's: 'ok', 'above target', 'not measurable', 'not served'
    why: str  # 'target', 'met already', 'budget', 'paper floor', 'not measurable', 'not served'
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in dataclasses.asdict(self).items()}


@dataclass
class Sizing:
    members: dict[tuple[int, int, float], int]
    base: Any  # the job whose ensembles give every member its stop rule (extra full-curve ensembles)
    plans: list[QuantityPlan] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    messages: dict[tuple[int, int], list[str]] = field(default_factory=dict)
    ro_new: dict[tuple[int, int], list[float]] = field(default_factory=dict)  # added full-curve values
    source: str = ""
    spent: float = 0.0  # core-hours this pass added


def forecast_table(job, result_files: list[str]):
    """(source, table) the sizing forecasts from: the results being refined where they measure the job's
    variant and dimensions (as --plan --calibrate), else the packaged table (standard variant), else
    (reason, None)."""
    from ..analysis.reader import ResultFileError

    dims = {d for d, _, _ in job.members()}
    try:
        variant, table = fcast.measure(list(result_files))
    except ResultFileError as e:
        raise InputError(str(e)) from None
    table = {k: m for k, m in table.items() if k[0] in dims}
    if variant == job.variant and table:
        Ls = ", ".join(f"{d}D {L}" for d, L in sorted(table))
        return f"the refined results (measured at {Ls})", table
    if job.variant != (pv := fcast.packaged_variant()):
        return f"none: the results measure no {job.variant} peak and the packaged table is of {pv}", None
    made_by, packaged = fcast.load_table()
    return f"packaged measurements (hpcepm/plan/forecast.json, {made_by})", packaged


def _job_of(base, members):
    return base.with_members(members, Path(base.output).parent / "sizing.yaml", "sizing")


def _at_L(members, dim: int, L: int) -> dict[float, tuple[tuple[int, int, float], int]]:
    return {k[2]: (k, n) for k, n in members.items() if k[0] == dim and k[1] == L}


def _targeted(items, keyset, targets):
    """(item, quantity key, tag) of each forecast item this sizing works on: a refined (D, L) and a quantity
    with a target; tag tells the two half-maximum crossings of one (D, L) apart."""
    for it in items:
        if (it.dim, it.L) not in keyset:
            continue
        q = next((k for k, v in QUANTITIES.items() if v == it.quantity), None)
        if q is None or q not in targets:
            continue
        yield it, q, (it.dim, it.L, it.quantity, it.value if q == "fwhm" else 0)


def size(job, members: dict, keys: list[tuple[int, int]], targets: dict[str, float], result_files: list[str],
         cost_h, budget_left: float | None, window_keys: dict | None = None) -> Sizing:
    """The forecast pass of the module docstring on `members` (refine's greedy result) at the (D, L) in
    `keys`. cost_h(dim, L, value, stop) -> core-hours per sample; budget_left: core-hours still free
    (None: no limit). window_keys: (D, L) -> the refined window's x values (where the paper floor
    applies)."""
    from ..analysis import paper

    decl = variants.get(job.variant)
    sz = Sizing(dict(members), job)
    source, table = forecast_table(job, result_files)
    sz.source = source
    if table is None:
        sz.notes.append(f"no forecast ({source}): samples not sized per quantity")
        return sz
    pap = paper.for_variant(job.variant)
    pdims = pap.dims if pap is not None else {}
    a_pack = fcast.packaged_exponents(fcast.load_table()[1])
    spent = 0.0

    def fits(extra: float) -> bool:
        return budget_left is None or spent + extra <= budget_left * (1 + 1e-12)

    # -- R_o windows
    extra_ens = []
    for dim, L in keys:
        m = fcast.measured_at(table, dim, L, pdims.get(dim), a_pack)
        full = {x: n for x, (k, n) in _at_L(sz.members, dim, L).items()
                if _full_curves(job.member_stop(dim, L, x))}
        if m is None or not full or not (math.isfinite(m.s_D) and math.isfinite(m.slope) and m.slope > 0):
            continue
        cands = [v for v, _ in m.x_o_cands] or ([m.x_o] if math.isfinite(m.x_o) else [])
        if not cands:
            continue
        fx = sorted(decl.axis_of(v) for v in full)
        step = float(np.median(np.diff(fx))) if len(fx) >= 2 else 0.02
        n_full = float(np.median(list(full.values())))
        c_o = m.c_o if math.isfinite(m.c_o) else 1.0
        err = c_o * m.s_D / math.sqrt(n_full) / m.slope
        gap = DEFAULT_Z * m.s_D / (math.sqrt(n_full) * m.slope)
        margin = RO_MARGIN_STEPS * step
        a, b = decl.axis_range
        lo_need = max(min(cands) - err - max(margin, gap), a + step / 2)
        hi_need = min(max(cands) + err + margin, b - step / 2)
        all_x = [decl.axis_of(v) for v in _at_L(sz.members, dim, L)]
        new_x, blocked = [], []
        k = 1
        while fx[-1] + (k - 1) * step < hi_need - 1e-12:
            new_x.append(round(fx[-1] + k * step, 12))
            k += 1
        k, lowest = 1, fx[0]
        while lowest > lo_need + 1e-12 and fx[0] - k * step > a:
            x = round(fx[0] - k * step, 12)
            k += 1
            hit = [e for e in all_x if abs(x - e) < step / 2 - 1e-12]
            if not hit:
                new_x.append(x)
                lowest = x
                continue
            # a stopped value sits there: the full curve goes halfway to the next value above it
            e = min(hit, key=lambda e: abs(x - e))
            up = min((v for v in all_x + new_x if v > e + 1e-12), default=math.inf)
            mid = round((e + up) / 2, 12) if math.isfinite(up) else math.nan
            if math.isfinite(mid) and mid < fx[0] and mid not in new_x:
                new_x.append(mid)
                lowest = mid
            else:
                blocked.append(e)
        msgs = sz.messages.setdefault((dim, L), [])
        where = (f"R_o {', '.join(f'{v:.3g}' for v in cands)} +- {err:.2g} (forecast) +- margin "
                 f"{margin:.2g} needs full curves over {lo_need:.4g}..{hi_need:.4g}")
        if blocked:
            msgs.append(f"{where}; {decl.axis_name} = {', '.join(f'{x:g}' for x in sorted(blocked))} are "
                        "stopped samples there (no full curves: they cannot judge O) with no room beside "
                        "them")
        if not new_x:
            if not blocked:
                msgs.append(f"{where}: bracketed by the full-curve window {fx[0]:.4g}..{fx[-1]:.4g}")
            continue
        total = len(all_x) + len(new_x)
        if total > MAX_VALUES_PER_L:
            msgs.append(f"{where}: R_o cannot be bracketed within the cap of {MAX_VALUES_PER_L} "
                        f"{decl.axis_name} values per L: it would need {total} ({len(new_x)} new at step "
                        f"{step:g}); not extended")
            continue
        vals = sorted(decl.value_of(x) for x in new_x)
        n0 = int(round(n_full))
        # the new values join a full-curve ensemble of this L (its stop rule, its fixed R for control M)
        e0 = next(e for e in job.ensembles if e.dim == dim and L in e.L and _full_curves(e.stop))
        extra = sum(n0 * cost_h(dim, L, v, e0.stop) for v in vals)
        if not fits(extra):
            msgs.append(f"{where}: {len(vals)} full-curve values ({min(new_x):g}..{max(new_x):g}) would cost "
                        f"{extra:.3g} core-hours, over the --budget left: not extended")
            continue
        spent += extra
        ens = (dataclasses.replace(e0, L=(L,), M=tuple(vals), samples={L: n0}) if decl.uses_M
               else dataclasses.replace(e0, L=(L,), R=tuple(vals), samples={L: n0}))
        extra_ens.append(ens)
        for v in vals:
            sz.members[(dim, L, float(v))] = n0
        sz.ro_new[(dim, L)] = sorted(new_x)
        msgs.append(f"{where}: full-curve window {fx[0]:.4g}..{fx[-1]:.4g} extended by {len(new_x)} "
                    f"{decl.axis_name} value(s) at step {step:g} to {min(fx[0], min(new_x)):.4g}.."
                    f"{max(fx[-1], max(new_x)):.4g}, {n0} samples each")
    if extra_ens:
        sz.base = dataclasses.replace(job, ensembles=tuple(job.ensembles) + tuple(extra_ens))
    base = sz.base

    def forecast_now():
        return fcast.forecast(_job_of(base, sz.members), "", table, pdims, a_pack)

    keyset = set(keys)
    first = forecast_now()
    # "now": the forecast of the job being refined, as it is
    before = {(i.dim, i.L, i.quantity, i.value if i.quantity == "FWHM crossings" else 0): i
              for i in fcast.forecast(job, "", table, pdims, a_pack).items if (i.dim, i.L) in keyset}
    why: dict[tuple, str] = {}

    def raise_to(points: list[float], dim: int, L: int, need: int) -> bool:
        nonlocal spent
        at = _at_L(sz.members, dim, L)
        ups = [(at[v][0], at[v][1]) for v in points if v in at and at[v][1] < need]
        extra = sum((need - n) * cost_h(dim, L, k[2], base.member_stop(dim, L, k[2])) for k, n in ups)
        if not ups:
            return True
        if not fits(extra):
            return False
        spent += extra
        for k, _ in ups:
            sz.members[k] = need
        return True

    fc = first
    for _ in range(SIZING_ROUNDS):
        changed = False
        for it, q, tag in _targeted(fc.items, keyset, targets):
            if it.status in ("not served", "not measurable") or not math.isfinite(it.error):
                why.setdefault(tag, it.status)
                continue
            if it.error <= targets[q]:
                why.setdefault(tag, "met already")
                continue
            need = samples_for(int(max(it.n, 1)), it.error, targets[q])
            if need is None:
                continue
            pts = _points_for(q, it, table, base, sz.members, pdims, a_pack, decl)
            if raise_to(pts, it.dim, it.L, need):
                why[tag] = "target"
                changed = True
            else:
                why[tag] = "budget"
        if not changed:
            break
        fc = forecast_now()
    # -- the paper floor
    for dim, L in keys:
        pd = pdims.get(dim)
        floor = pd.lower_count(L) if pd is not None else None
        if floor is None:
            continue
        items = [i for i in fc.items if (i.dim, i.L) == (dim, L)
                 and next((k for k, v in QUANTITIES.items() if v == i.quantity), None) in targets]
        ok = bool(items) and all(
            i.status == "not served" or (i.status in ("ok", "above target") and math.isfinite(i.error)
                                         and i.error <= targets[_key(i.quantity)] * (1 + 1e-9))
            for i in items)
        xs = (window_keys or {}).get((dim, L))
        at = _at_L(sz.members, dim, L)
        stopped = [v for v in at if not _full_curves(base.member_stop(dim, L, v))
                   and (xs is None or any(abs(decl.axis_of(v) - x) < 1e-9 for x in xs))]
        low = [v for v in stopped if at[v][1] < floor]
        if not low:
            continue
        if ok:
            sz.notes.append(f"D={dim} L={L}: {len(low)} stopped point(s) below the paper's lower count "
                            f"{floor}: the forecast says their samples suffice for every target")
            continue
        if raise_to(low, dim, L, floor):
            for i in items:
                tag = (i.dim, i.L, i.quantity, i.value if i.quantity == "FWHM crossings" else 0)
                if i.quantity in ("R_c(L)", "peak height", "FWHM crossings") and why.get(tag) != "target":
                    why[tag] = "paper floor"
            sz.notes.append(f"D={dim} L={L}: {len(low)} stopped point(s) raised to the paper's lower count "
                            f"{floor} (the forecast does not say fewer suffice)")
        else:
            sz.notes.append(f"D={dim} L={L}: the paper's lower count {floor} at {len(low)} point(s) would "
                            "exceed the --budget left: not applied")
    final = forecast_now()
    for it, q, tag in _targeted(final.items, keyset, targets):
        b4 = before.get(tag)
        # the status against this target (the forecast's own is against forecast.TARGETS)
        status = it.status
        if status in ("ok", "above target") and math.isfinite(it.error):
            status = "ok" if it.error <= targets[q] * (1 + 1e-9) else "above target"
        sz.plans.append(QuantityPlan(
            it.dim, it.L, it.quantity, targets[q], b4.error if b4 else math.nan, it.error,
            b4.n if b4 else math.nan, it.n, status, why.get(tag, it.status),
            it.note if status == "not measurable" else ""))
    sz.spent = spent
    return sz


def _full_curves(stop: str) -> bool:
    """Whether members with this stop rule keep full stress curves (R_o and the stress-strain curves)."""
    return stops.get(stop).full_curves


def _key(quantity: str) -> str:
    return next(k for k, v in QUANTITIES.items() if v == quantity)


def _points_for(q: str, it, table, base, members, pdims, a_pack, decl) -> list[float]:
    """The job values a quantity's error rests on (module docstring, samples)."""
    at = _at_L(members, it.dim, it.L)
    vals = sorted(at)
    xs = {v: decl.axis_of(v) for v in vals}
    if q in ("rc", "height"):
        m = fcast.measured_at(table, it.dim, it.L, pdims.get(it.dim), a_pack)
        lo, hi = m.x_c - m.h_left, m.x_c + m.h_right
        return [v for v in vals if lo <= xs[v] <= hi]
    if q == "fwhm":
        return [min(vals, key=lambda v: abs(xs[v] - it.value))]
    full = [v for v in vals if _full_curves(base.member_stop(it.dim, it.L, v))]
    if not full:
        return []
    m = fcast.measured_at(table, it.dim, it.L, pdims.get(it.dim), a_pack)
    cands = [c for c, _ in m.x_o_cands] or [it.value]
    pick = set()
    for c in cands:
        pick |= set(sorted(full, key=lambda v: abs(xs[v] - c))[:2])
    lo, hi = min(xs[v] for v in pick), max(xs[v] for v in pick)
    return [v for v in full if lo <= xs[v] <= hi]


def format_sizing(plans: list[QuantityPlan], source: str, targets: dict[str, float]) -> list[str]:
    """The per-quantity lines of the refine printout."""
    if not plans:
        return []
    out = [f"samples sized by the error forecast ({source}); targets "
           + ", ".join(f"{k}={v:g}" for k, v in targets.items()) + ":",
           f"  {'D':>2} {'L':>5}  {'quantity':<15} {'target':>7} {'err now':>8} {'err new':>8} "
           f"{'n now':>6} {'n new':>6}  why"]

    def f(v: float, rel: bool) -> str:
        if not math.isfinite(v):
            return "-"
        return f"{v:.1%}" if rel else f"{v:.2g}"

    for p in plans:
        rel = p.quantity in ("peak height", "FWHM crossings")
        out.append(f"  {p.dim:>2} {p.L:>5}  {p.quantity:<15} {f(p.target, rel):>7} "
                   f"{f(p.error_before, rel):>8} {f(p.error_after, rel):>8} "
                   f"{fcast.format_number(p.n_before, 4):>6} {fcast.format_number(p.n_after, 4):>6}  "
                   f"{p.why}" + (f" ({p.note})" if p.note else ""))
    return out
