"""Write the analysis: summary.json (every number), summary_*.csv (the tables), report.md (readable alone).

JSON has no NaN: an undefined number is written as null, next to a `reason` string where there is one.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from .overshoot import RULE as OVERSHOOT_RULE
from .pipeline import Analysis, DimResult
from .stats import OBSERVABLES

SUMMARY_VERSION = 1


def _num(v: Any) -> Any:
    if isinstance(v, float) or hasattr(v, "dtype"):
        v = float(v)
        return v if math.isfinite(v) else None
    return v


def _clean(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, bool) or o is None or isinstance(o, str):
        return o
    if isinstance(o, int):
        return o
    return _num(o)


def _overshoots(a: Analysis) -> dict[int, Any]:
    return {id(p): o for dr in a.dims for lr in dr.Ls for p, o in zip(lr.points, lr.overshoots, strict=True)}


def point_rows(a: Analysis) -> list[dict[str, Any]]:
    rows = []
    ovs = _overshoots(a)
    for p in a.points:
        r = {
            "D": p.dim,
            "L": p.L,
            "N": p.N,
            "R": p.R,
            "M": p.M,
            a.control: p.x,
            "n_done": p.n_done,
            "n_total": p.n_total,
            "n_pending": p.n_pending,
            "n_failed": p.n_failed,
            "n_checkpointed": p.n_checkpointed,
            "complete": p.complete,
            "cpu_s": p.cpu_s,
        }
        for name in OBSERVABLES:
            o = p.obs[name]
            r.update(
                {
                    f"{name}_mean": o.mean,
                    f"{name}_se": o.se,
                    f"{name}_var": o.var,
                    f"{name}_var_err": o.var_err,
                    f"chi_{name}": o.chi,
                    f"chi_{name}_err": o.chi_err,
                }
            )
        ov = ovs[id(p)]
        r.update({"overshoot": ov.size, "overshoot_se": ov.se, "overshoots": ov.overshoots,
                  "overshoot_reason": ov.reason})
        rows.append(r)
    return rows


def curve_rows(a: Analysis) -> dict[str, Any]:
    """Mean sigma(gamma) and n(gamma) with standard errors per point, on the job's strain grid."""
    return {
        "gamma": a.campaign.gamma.tolist(),
        "points": [
            {"D": p.dim, "L": p.L, a.control: p.x, "n_done": p.n_done, "sigma_mean": p.mean_sigma.tolist(),
             "sigma_se": p.se_sigma.tolist(), "n_mean": p.mean_n.tolist(), "n_se": p.se_n.tolist()}
            for p in a.points
        ],
    }


def L_rows(a: Analysis) -> list[dict[str, Any]]:
    rows = []
    for dr in a.dims:
        for lr in dr.Ls:
            r: dict[str, Any] = {
                "D": lr.dim,
                "L": lr.L,
                "N": lr.N,
                "complete": all(p.complete for p in lr.points),
            }
            for name in OBSERVABLES:
                ps = lr.peaks[name]
                r.update(
                    {
                        f"{name}_x_c": ps.peak.x_c,
                        f"{name}_x_c_err": ps.x_c_err,
                        f"{name}_peak": ps.peak.height,
                        f"{name}_peak_err": ps.height_err,
                        f"{name}_fwhm": ps.peak.fwhm,
                        f"{name}_fwhm_err": ps.fwhm_err,
                        f"{name}_reason": ps.peak.reason,
                    }
                )
            r.update({"x_o": lr.onset.x_o, "x_o_upper": lr.onset.x_upper, "x_o_reason": lr.onset.reason})
            rows.append(r)
    return rows


def _exponents(dr: DimResult, name: str) -> dict[str, Any]:
    D = dr.dim
    pf, ff, rc, col = dr.peak_fit[name], dr.fwhm_fit[name], dr.rc_fit[name], dr.collapse[name]
    a, da = pf.params["s"], pf.errors["s"]
    c, dc = -ff.params["s"], ff.errors["s"]

    def nu(cv: float, dcv: float) -> tuple[float, float]:
        if not (math.isfinite(cv) and cv != 0):
            return float("nan"), float("nan")
        return 1.0 / (D * cv), dcv / (D * cv * cv)

    nu_f, dnu_f = nu(c, dc)
    nu_c, dnu_c = nu(col.c, col.c_err)
    return {
        "peak_fit": {
            "a": a,
            "a_err": da,
            "A": pf.params["A"],
            "chi2": pf.chi2,
            "dof": pf.dof,
            "n_L": pf.n_points,
            "gammabar_over_nu": D * a,
            "gammabar_over_nu_err": D * da,
            "reason": pf.reason,
        },
        "fwhm_fit": {
            "c": c,
            "c_err": dc,
            "A": ff.params["A"],
            "chi2": ff.chi2,
            "dof": ff.dof,
            "n_L": ff.n_points,
            "nu": nu_f,
            "nu_err": dnu_f,
            "reason": ff.reason,
        },
        "x_c_fit": {
            "x_c_inf": rc.params["x_inf"],
            "x_c_inf_err": rc.errors["x_inf"],
            "A": rc.params["A"],
            "A_err": rc.errors["A"],
            "b": rc.params["b"],
            "b_err": rc.errors["b"],
            "chi2": rc.chi2,
            "dof": rc.dof,
            "n_L": rc.n_points,
            "reason": rc.reason,
            "note": rc.note,
        },
        "collapse": {
            "a": col.a,
            "a_err": col.a_err,
            "c": col.c,
            "c_err": col.c_err,
            "quality": col.quality,
            "terms": col.terms,
            "n_L": col.n_curves,
            "bootstrap_replicates": int(col.boot.shape[0]),
            "gammabar_over_nu": D * col.a,
            "gammabar_over_nu_err": D * col.a_err,
            "nu": nu_c,
            "nu_err": dnu_c,
            "reason": col.reason,
        },
    }


def cost_rows(a: Analysis) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    pts = [
        {
            "D": pc.dim,
            "L": pc.L,
            a.control: pc.x,
            "n_done": pc.n,
            "cpu_s": pc.cpu_s,
            "rel_err_chi_dn_max": pc.rel_err,
            "se_dn_max_mean": pc.se_mean,
            "slope_log_err_log_cpu": pc.slope,
            "cpu_s_for_target": pc.cpu_target,
            "samples_for_target": pc.n_target,
            "subsamples": {"k": pc.k.tolist(), "cpu_s": pc.cpu_k.tolist(), "rel_err": pc.err_k.tolist()},
        }
        for pc in a.costs
    ]
    Ls = [
        {
            "D": lc.dim,
            "L": lc.L,
            "cpu_s": lc.cpu_s,
            "max_rel_err": lc.max_rel_err,
            "median_slope": lc.median_slope,
            "cpu_s_projected": lc.cpu_projected,
            "cpu_s_extra": lc.cpu_extra,
        }
        for lc in a.L_costs
    ]
    return pts, Ls


def summary(a: Analysis, figures: list[str], skipped: list[str]) -> dict[str, Any]:
    c = a.campaign
    cp, cl = cost_rows(a)
    incomplete = [
        f"D={p.dim} L={p.L} {a.control}={p.x:.6g}: {p.n_done}/{p.n_total} done"
        for p in a.points
        if not p.complete
    ]
    return _clean(
        {
            "summary_version": SUMMARY_VERSION,
            "files": c.paths,
            "job_hash": c.job_hash,
            "job_name": c.job_name,
            "variant": c.variant,
            "control_parameter": a.control,
            "options": {
                "bootstrap": a.options.bootstrap,
                "seed": a.options.seed,
                "target_error": a.options.target_error,
                "plateau_fraction": a.options.plateau_fraction,
                "overshoot_z": a.options.overshoot_z,
            },
            "tasks": {"total": int(c.status.size), "done": int(c.done.sum())},
            "incomplete_points": incomplete,
            "notes": a.notes,
            "points": point_rows(a),
            "curves": curve_rows(a),
            "per_L": L_rows(a),
            "exponents": {
                f"D{dr.dim}": {name: _exponents(dr, name) for name in OBSERVABLES} for dr in a.dims
            },
            "cost": {"points": cp, "per_L": cl},
            "figures": figures,
            "figures_skipped": skipped,
        }
    )


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys and not isinstance(r[k], dict))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})


def _f(v: Any, nd: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, float):
        return f"{v:.{nd}g}"
    return str(v)


def _pm(v: Any, e: Any, nd: int = 4) -> str:
    if v is None or e is None:  # an error bar without its value says nothing
        return _f(v, nd)
    return f"{_f(v, nd)} ± {_f(e, 2)}"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def markdown(s: dict[str, Any]) -> str:
    x = s["control_parameter"]
    o = s["options"]
    L: list[str] = [f"# hpcepm analysis: {s['job_name'] or 'job'} ({s['variant']})", ""]
    L += [
        f"Files: {', '.join(s['files'])}  ",
        f"job_hash: `{s['job_hash']}`  ",
        f"Tasks done: {s['tasks']['done']} of {s['tasks']['total']}. Control parameter x = {x}"
        + (" (1/M plays the role of R: large 1/M is ductile)" if x == "1/M" else "")
        + ".  ",
        f"Bootstrap: {o['bootstrap']} replicates, seed {o['seed']}.",
        "",
    ]
    if s["incomplete_points"]:
        L += ["**Incomplete points** (statistics use the done samples only; flagged `*` below):", ""]
        L += [f"- {t}" for t in s["incomplete_points"]] + [""]
    else:
        L += ["All points complete.", ""]
    for n in s["notes"]:
        L.append(f"> note: {n}")
    L += [
        "## Conventions",
        "",
        "- chi_dis = N Var(X), Var the unbiased sample variance over done samples, N = L^D;",
        "  errors on means are standard errors; on variances, chi_dis, peak positions/heights/widths and",
        "  collapse exponents the standard deviation over bootstrap replicates (resampling the samples of",
        "  each point).",
        f"- x_c(L) ({x}_c): vertex of a local parabola fit to the points within 80% of the chi_dis maximum;",
        "  FWHM from linearly interpolated half-maximum crossings (— with a reason if not bracketed).",
        "- peak ~ N^a and FWHM ~ N^-c with N = L^D, so (paper, in L) gammabar/nu = D a and 1/nu = D c.",
        f"- x_c(N) = {x}_c,inf - A N^-b (weighted least squares).",
        f"- Overshoot rule ({x}_o): {OVERSHOOT_RULE}",
        f"  Here f = {o['plateau_fraction']}, z = {o['overshoot_z']}.",
        "",
    ]
    L += ["## Points", ""]
    rows = []
    for p in s["points"]:
        flag = "" if p["complete"] else " *"
        rows.append(
            [
                str(p["D"]),
                str(p["L"]),
                _f(p[x], 6) + flag,
                f"{p['n_done']}/{p['n_total']}",
                _pm(p["dn_max_mean"], p["dn_max_se"]),
                _pm(p["chi_dn_max"], p["chi_dn_max_err"]),
                _pm(p["dsig_max_mean"], p["dsig_max_se"]),
                _pm(p["chi_dsig_max"], p["chi_dsig_max_err"]),
                _f(p["cpu_s"]),
            ]
        )
    L += _table(
        ["D", "L", x, "done", "<dn_max>", "chi_dis(dn_max)", "<dsig_max>", "chi_dis(dsig_max)", "CPU s"], rows
    ) + [""]
    L += ["## Per L: peak of chi_dis and overshoot onset", ""]
    rows = []
    for r in s["per_L"]:
        parts = (("peak", r["dn_max_reason"]), (f"{x}_o", r["x_o_reason"]))
        why = "; ".join(f"{w}: {t}" for w, t in parts if t)
        rows.append(
            [
                str(r["D"]),
                str(r["L"]),
                str(r["N"]) + ("" if r["complete"] else " *"),
                _pm(r["dn_max_x_c"], r["dn_max_x_c_err"]),
                _pm(r["dn_max_peak"], r["dn_max_peak_err"]),
                _pm(r["dn_max_fwhm"], r["dn_max_fwhm_err"]),
                _pm(r["dsig_max_x_c"], r["dsig_max_x_c_err"]),
                _f(r["x_o"]) + (f" (< {_f(r['x_o_upper'])})" if r["x_o_upper"] is not None else ""),
                why,
            ]
        )
    L += _table(
        ["D", "L", "N", f"{x}_c (dn_max)", "peak", "FWHM", f"{x}_c (dsig_max)", f"{x}_o", "remarks"], rows
    ) + [""]
    L += ["## Exponents across L", ""]
    rows = []
    for dkey, per in s["exponents"].items():
        for name, e in per.items():
            pf, ff, rc, col = e["peak_fit"], e["fwhm_fit"], e["x_c_fit"], e["collapse"]
            rows.append(
                [
                    dkey,
                    name,
                    _pm(pf["a"], pf["a_err"]),
                    _pm(pf["gammabar_over_nu"], pf["gammabar_over_nu_err"]),
                    _pm(ff["c"], ff["c_err"]),
                    _pm(ff["nu"], ff["nu_err"]),
                    _pm(col["a"], col["a_err"]) + " / " + _pm(col["c"], col["c_err"]),
                    _pm(rc["x_c_inf"], rc["x_c_inf_err"]) + ", b = " + _pm(rc["b"], rc["b_err"]),
                    "; ".join(
                        f"{what}: {t}"
                        for what, t in (("peak fit", pf["reason"]), ("FWHM fit", ff["reason"]),
                                        ("collapse", col["reason"]), (f"{x}_c fit", rc["reason"]),
                                        (f"{x}_c fit", rc["note"]))
                        if t
                    ),
                ]
            )
    L += _table(
        [
            "D",
            "X",
            "a (peak ~ N^a)",
            "gammabar/nu",
            "c (FWHM ~ N^-c)",
            "nu",
            "collapse a / c",
            f"{x}_c,inf, b",
            "remarks",
        ],
        rows,
    ) + [""]
    L += [
        "## Error against run time",
        "",
        f"Error = relative error of chi_dis(dn_max); target {o['target_error']:g} (`--target-error`);",
        "the projection assumes error ~ (CPU time)^-1/2 (the measured slope of log error vs log CPU",
        "is shown).",
        "",
    ]
    rows = [
        [
            str(r["D"]),
            str(r["L"]),
            _f(r["cpu_s"]),
            _f(r["max_rel_err"], 3),
            _f(r["median_slope"], 3),
            _f(r["cpu_s_projected"]),
            _f(r["cpu_s_extra"]),
        ]
        for r in s["cost"]["per_L"]
    ]
    L += _table(
        ["D", "L", "CPU s spent", "largest rel. error", "median slope", "CPU s for target", "extra CPU s"],
        rows,
    ) + [""]
    rows = [
        [
            str(r["D"]),
            str(r["L"]),
            _f(r[x], 6),
            str(r["n_done"]),
            _f(r["cpu_s"]),
            _f(r["rel_err_chi_dn_max"], 3),
            _f(r["samples_for_target"]),
            _f(r["cpu_s_for_target"]),
        ]
        for r in s["cost"]["points"]
    ]
    L += _table(
        ["D", "L", x, "samples", "CPU s", "rel. error", "samples for target", "CPU s for target"], rows
    )
    L += ["", "## Figures", ""]
    L += [f"- [{f}]({f})" for f in s["figures"]]
    L += [f"- not drawn: {t}" for t in s["figures_skipped"]]
    return "\n".join(L) + "\n"


def write_report(s: dict[str, Any], out: Path) -> list[str]:
    """Write summary.json, summary_{points,per_L,cost_points,cost_per_L}.csv and report.md into out."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(s, indent=1, allow_nan=False) + "\n")
    write_csv(out / "summary_points.csv", s["points"])
    write_csv(out / "summary_per_L.csv", s["per_L"])
    write_csv(out / "summary_cost_points.csv", s["cost"]["points"])
    write_csv(out / "summary_cost_per_L.csv", s["cost"]["per_L"])
    (out / "report.md").write_text(markdown(s))
    return [
        "summary.json",
        "summary_points.csv",
        "summary_per_L.csv",
        "summary_cost_points.csv",
        "summary_cost_per_L.csv",
        "report.md",
    ]
