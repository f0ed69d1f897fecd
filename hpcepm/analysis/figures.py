"""PNG figures (matplotlib Agg, no pyplot state): every figure is FIG_INCHES at FIG_DPI, i.e. 800 x 600 px.

Each `fig_*` function writes one file and returns its name, or returns None when the data do not allow
it (the caller records why). Error bars: standard errors for means, bootstrap for chi_dis and fits.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .pipeline import Analysis, DimResult, LResult  # noqa: E402
from .stats import PointStats, control_value  # noqa: E402

FIG_INCHES = (8.0, 6.0)
FIG_DPI = 100
FIG_PIXELS = (800, 600)
_LABEL = {"dn_max": r"$\Delta n_{\max}$", "dsig_max": r"$\Delta\sigma_{\max}$"}


def _figure(nrows: int = 1, ncols: int = 1):
    fig = Figure(figsize=FIG_INCHES, dpi=FIG_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig: Figure, out: Path, name: str) -> str:
    fig.tight_layout()
    # No bbox_inches='tight': the pixel size must stay FIG_PIXELS. No metadata: bitwise-stable files.
    fig.savefig(out / name, dpi=FIG_DPI, format="png", metadata={"Software": None})
    return name


def _log_axes(ax, xs, ys) -> None:
    """Log scales where the axis has positive finite data (matplotlib refuses log axes without any)."""
    for vals, setter in ((xs, ax.set_xscale), (ys, ax.set_yscale)):
        v = np.asarray(vals, dtype=float).ravel()
        if np.any(np.isfinite(v) & (v > 0)):
            setter("log")


def _xs(pts) -> np.ndarray:
    return np.array([p.x for p in pts])


def fig_order_parameters(a: Analysis, dr: DimResult, out: Path) -> str | None:
    fig, ax = _figure(1, 2)
    for j, name in enumerate(("dn_max", "dsig_max")):
        for lr in dr.Ls:
            pts = [p for p in lr.points if p.n_done >= 1]
            ax[0, j].errorbar(_xs(pts), [p.obs[name].mean for p in pts], yerr=[p.obs[name].se for p in pts],
                              marker="o", ms=3, capsize=2, label=f"L={lr.L}")
        ax[0, j].set_xlabel(a.control)
        ax[0, j].set_ylabel(r"$\langle$" + _LABEL[name] + r"$\rangle$")
        ax[0, j].legend(fontsize=8)
    fig.suptitle(f"D={dr.dim}: mean order parameters (error: standard error)")
    return _save(fig, out, f"order_parameters_D{dr.dim}.png")


def fig_chi(a: Analysis, dr: DimResult, out: Path) -> str | None:
    fig, ax = _figure(1, 2)
    for j, name in enumerate(("dn_max", "dsig_max")):
        for k, lr in enumerate(dr.Ls):
            pts = [p for p in lr.points if p.n_done >= 2]
            col = f"C{k % 10}"
            chi, err = [p.obs[name].chi for p in pts], [p.obs[name].chi_err for p in pts]
            ax[0, j].errorbar(_xs(pts), chi, yerr=err, marker="o", ms=3, capsize=2, color=col,
                              label=f"L={lr.L}")
            xc = lr.peaks[name].peak.x_c
            if math.isfinite(xc):
                ax[0, j].axvline(xc, color=col, lw=0.8, ls="--")
        ax[0, j].set_xlabel(a.control)
        ax[0, j].set_ylabel(r"$\chi_{dis} = N\,\mathrm{Var}$(" + _LABEL[name] + ")")
        ax[0, j].legend(fontsize=8)
    fig.suptitle(f"D={dr.dim}: disconnected susceptibility (bootstrap errors; dashed: peak position)")
    return _save(fig, out, f"chi_dis_D{dr.dim}.png")


def fig_peak_fwhm(a: Analysis, dr: DimResult, out: Path) -> str | None:
    N = np.array([lr.N for lr in dr.Ls], dtype=float)
    heights = [lr.peaks[n].peak.height for lr in dr.Ls for n in ("dn_max", "dsig_max")]
    if not np.any(np.isfinite(heights)):
        return None
    fig, ax = _figure(2, 2)
    c, D = a.control, dr.dim
    panels = (("peak height", dr.peak_fit, lambda p: (p.peak.height, p.height_err)),
              (f"FWHM in {c}", dr.fwhm_fit, lambda p: (p.peak.fwhm, p.fwhm_err)),
              (f"FWHM in r = ({c} - {c}_c(L))/{c}", dr.fwhm_r_fit, lambda p: (p.peak.fwhm_r, p.fwhm_r_err)))
    nus = []
    for j, (what, fits, get) in enumerate(panels):
        axj = ax[j // 2, j % 2]
        ys = []
        for k, name in enumerate(("dn_max", "dsig_max")):
            y, e = zip(*(get(lr.peaks[name]) for lr in dr.Ls), strict=True)
            ys += y
            axj.errorbar(N, y, yerr=e, marker="os"[k], ls="none", capsize=2, label=_LABEL[name])
            f = fits.get(name)
            if f is not None and f.ok:
                nn = np.geomspace(N.min(), N.max(), 50)
                s, ds = f.params["s"], f.errors["s"]
                axj.plot(nn, f.params["A"] * nn**s, f"C{k}-", lw=0.8, label=f"N^({s:.3f} ± {ds:.3f})")
                if j > 0 and s < 0:  # a width: the nu = 1/(D c) it gives, c = -s
                    nus.append(f"{name:8s} {what.split(' =')[0]:9s}: nu = {-1.0 / (D * s):.3f} ± "
                               f"{ds / (D * s * s):.3f}")
        _log_axes(axj, N, ys)
        axj.set_xlabel(f"N = L^{D}")
        axj.set_title(what + r" of $\chi_{dis}$", fontsize=9)
        axj.legend(fontsize=7)
    ax[1, 1].axis("off")
    ax[1, 1].text(0.02, 0.95, "nu = 1/(D c), FWHM ~ N^-c\n(reported: the FWHM in r)\n\n" + "\n".join(nus),
                  transform=ax[1, 1].transAxes, va="top", fontsize=8, family="monospace")
    fig.suptitle(f"D={D}: peak ~ N^a, FWHM ~ N^-c")
    return _save(fig, out, f"peak_fwhm_D{D}.png")


def fig_collapse(a: Analysis, dr: DimResult, out: Path, name: str = "dn_max") -> str | None:
    col = dr.collapse[name]
    if col.reason:
        return None
    free = dr.collapse_free.get(name)
    panels = [("x_c(L) = peak positions", col, None)]
    if free is not None and not free.reason:
        adjusted = dict(zip(free.N.tolist(), free.x_c.tolist(), strict=True))
        panels.append(("x_c(L) adjusted per size", free, adjusted))
    fig, ax = _figure(1, len(panels))
    D = dr.dim
    for j, (title, cl, adjusted) in enumerate(panels):
        axj = ax[0, j]
        for lr in dr.Ls:
            xc = lr.peaks[name].peak.x_c if adjusted is None else adjusted.get(float(lr.N), float("nan"))
            if not math.isfinite(xc):
                continue
            pts = [p for p in lr.points if p.n_done >= 2]
            x = _xs(pts)
            X = (x - xc) / x * lr.N**cl.c
            sc = lr.N ** (-cl.a)
            axj.errorbar(X, np.array([p.obs[name].chi for p in pts]) * sc,
                         yerr=np.array([p.obs[name].chi_err for p in pts]) * sc,
                         marker="o", ms=3, capsize=2, label=f"L={lr.L}")
        nu = 1.0 / (D * cl.c) if cl.c else float("nan")
        dnu = cl.c_err / (D * cl.c**2) if cl.c else float("nan")
        txt = (f"a = {cl.a:.3f} ± {cl.a_err:.3f}\n(gammabar/nu = {D * cl.a:.3f} ± {D * cl.a_err:.3f})\n"
               f"c = {cl.c:.3f} ± {cl.c_err:.3f}\n(nu = 1/(D c) = {nu:.3f} ± {dnu:.3f})\n"
               f"Q = {cl.quality:.2f} over {cl.terms} terms")
        axj.text(0.02, 0.98, txt, transform=axj.transAxes, va="top", fontsize=8, family="monospace")
        axj.set_xlabel(f"r N^c,  r = ({a.control} - {a.control}_c(L)) / {a.control}")
        axj.set_ylabel(r"$\chi_{dis}\,N^{-a}$ of " + _LABEL[name])
        axj.set_title(title, fontsize=9)
        axj.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"D={D}: scaling collapse")
    return _save(fig, out, f"collapse_D{D}.png")


def fig_rc_ro(a: Analysis, dr: DimResult, out: Path, name: str = "dn_max") -> str | None:
    N = np.array([lr.N for lr in dr.Ls], dtype=float)
    xc = np.array([lr.peaks[name].peak.x_c for lr in dr.Ls])
    dxc = np.array([lr.peaks[name].x_c_err for lr in dr.Ls])
    xo = np.array([lr.crossing.x_o for lr in dr.Ls])
    dxo = np.array([lr.crossing.err for lr in dr.Ls])
    ups = [lr.crossing_upward for lr in dr.Ls]
    xw = np.array([u.x_o if u is not None else np.nan for u in ups])
    dxw = np.array([u.err if u is not None else np.nan for u in ups])
    xs = np.array([lr.onset.x_o for lr in dr.Ls])
    xu = np.array([lr.onset.x_upper for lr in dr.Ls])
    if not (np.isfinite(xc).any() or np.isfinite(xo).any() or np.isfinite(xs).any()):
        return None
    fig, ax = _figure()
    c = a.control
    ax[0, 0].errorbar(N, xc, yerr=dxc, marker="o", ls="none", capsize=3, label=f"{c}_c(L) (peak of chi_dis)")
    ax[0, 0].errorbar(N, xo, yerr=np.where(np.isfinite(dxo), dxo, 0.0), marker="s", ls="none", capsize=3,
                      label=f"{c}_o(L) (overshoot appears, from large {c}; bootstrap error)")
    if np.isfinite(xw).any():
        ax[0, 0].errorbar(N * 0.96, xw, yerr=np.where(np.isfinite(dxw), dxw, 0.0), marker="D", ms=4,
                          ls="none", capsize=2, mfc="none",
                          label=f"first zero of the overshoot from small {c}")
    up = np.where(np.isfinite(xu), xu - xs, 0.0)
    ax[0, 0].errorbar(N * 1.04, xs, yerr=[np.zeros_like(up), up], marker="v", ms=4, ls="none", capsize=2,
                      color="0.5", label=f"significance bracket (largest {c} with O > z SE, next {c})")
    f = dr.rc_fit[name]
    if f.ok:
        nn = np.geomspace(N.min(), N.max() * 4, 80)
        p, e = f.params, f.errors
        lab = f"{c}_c,inf = {p['x_inf']:.4f} ± {e['x_inf']:.4f}, b = {p['b']:.3f} ± {e['b']:.3f}"
        ax[0, 0].plot(nn, p["x_inf"] - p["A"] * nn ** (-p["b"]), "k-", lw=0.8, label=lab)
        ax[0, 0].axhline(p["x_inf"], color="k", ls=":", lw=0.8)
    _log_axes(ax[0, 0], N, [])
    ax[0, 0].set_xlabel(f"N = L^{dr.dim}")
    ax[0, 0].set_ylabel(c)
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f"D={dr.dim}: {c}_c(N) = {c}_c,inf - A N^-b and {c}_o(N)")
    return _save(fig, out, f"rc_ro_D{dr.dim}.png")


def _largest_L_done(dr: DimResult) -> tuple[LResult, list[PointStats]]:
    """The largest L of the dimension and its points with at least one sample done."""
    lr = dr.Ls[-1]
    return lr, [p for p in lr.points if p.n_done >= 1]


def fig_stress_strain(a: Analysis, dr: DimResult, out: Path) -> str | None:
    lr, pts = _largest_L_done(dr)
    if not pts:
        return None
    xs = _xs(pts)
    centre = lr.onset.x_o if math.isfinite(lr.onset.x_o) else xs[len(xs) // 2]
    j = int(np.argmin(np.abs(xs - centre)))
    sel = pts[max(0, j - 2) : j + 4]
    g = a.campaign.gamma
    fig, ax = _figure()
    for k, p in enumerate(sel):
        ov = lr.overshoots[lr.points.index(p)]
        lab = f"{a.control}={p.x:.4g}" + (" (overshoot)" if ov.overshoots else "")
        ax[0, 0].plot(g, p.mean_sigma, color=f"C{k}", label=lab)
        lo, hi = p.mean_sigma - p.se_sigma, p.mean_sigma + p.se_sigma
        ax[0, 0].fill_between(g, lo, hi, color=f"C{k}", alpha=0.3)
    ax[0, 0].set_xlabel(r"$\gamma$")
    ax[0, 0].set_ylabel(r"$\langle\sigma\rangle(\gamma)$ ± standard error")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f"D={dr.dim}, L={lr.L}: mean stress-strain curves near the overshoot onset")
    return _save(fig, out, f"stress_strain_D{dr.dim}.png")


def fig_single_samples(a: Analysis, dr: DimResult, out: Path) -> str | None:
    lr, pts = _largest_L_done(dr)
    if not pts:
        return None
    cases = [("brittle", pts[0]), ("ductile", pts[-1])] if len(pts) > 1 else [("only", pts[0])]
    g = a.campaign.gamma
    fig, ax = _figure(2, 1)
    for k, (what, p) in enumerate(cases):
        row = int(p.rows[0])
        lab = f"{what}: {a.control}={p.x:.4g}, sample {int(a.campaign.sample[row])}"
        ax[0, 0].plot(g, a.campaign.sigma[row], color=f"C{k}", label=lab)
        ax[1, 0].plot(g, a.campaign.n[row], color=f"C{k}", label=lab)
    ax[0, 0].set_ylabel(r"$\sigma(\gamma)$")
    ax[1, 0].set_ylabel(r"$n(\gamma)$")
    ax[1, 0].set_xlabel(r"$\gamma$")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f"D={dr.dim}, L={lr.L}: single samples")
    return _save(fig, out, f"single_samples_D{dr.dim}.png")


def fig_snapshots(a: Analysis, out: Path) -> list[str]:
    names = []
    for s in a.campaign.snapshots:
        if s.counts.shape[0] == 0 or s.gamma.size == 0:
            continue
        img = s.counts[0, -1]
        where = ""
        if s.dim == 3:
            img, where = img[:, :, 0], ", plane z=0"
        fig, ax = _figure()
        im = ax[0, 0].imshow(img.T, origin="lower", cmap="viridis", interpolation="nearest")
        fig.colorbar(im, ax=ax[0, 0], label="plastic events per site")
        row = int(s.rows[0])
        c = a.campaign
        x = control_value(c.variant, float(c.R[row]), float(c.M[row]))
        ax[0, 0].set_title(f"D={s.dim}, L={s.L}, {a.control}={x:.4g}, sample {int(c.sample[row])}, "
                           f"gamma={s.gamma[-1]:.4g}{where}")
        ax[0, 0].set_xlabel("x")
        ax[0, 0].set_ylabel("y")
        names.append(_save(fig, out, f"snapshot_D{s.dim}_L{s.L}.png"))
    return names


def fig_error_time(a: Analysis, out: Path) -> str | None:
    """One curve per L of the chi_dis(dn_max) peak's errors against the CPU time of the subsample, with
    the t^-1/2 projection from the last point to the target (cost.peak_cost)."""
    pcs = [lr.peak_cost for dr in a.dims for lr in dr.Ls if lr.peak_cost is not None]
    pcs = [pc for pc in pcs if np.any(np.isfinite(pc.height.err_f)) and np.all(pc.cpu_f > 0)]
    if not pcs:
        return None
    fig, ax = _figure(1, 2)
    panels = ((0, "height", "relative error of the peak height", a.options.target_error),
              (1, "x_c", f"error of {a.control}_c(L)", a.options.target_rc_error))
    for j, what, ylabel, target in panels:
        axj = ax[0, j]
        ts, es = [], []
        for k, pc in enumerate(pcs):
            pr = pc.height if what == "height" else pc.x_c
            col = f"C{k % 10}"
            flag = " (unreliable)" if pr.unreliable else ""
            axj.plot(pc.cpu_f, pr.err_f, color=col, marker="o", ms=3, label=f"D={pc.dim}, L={pc.L}{flag}")
            ts.extend(pc.cpu_f)
            es.extend(pr.err_f)
            t1, e1 = float(pc.cpu_f[-1]), float(pr.err_f[-1])
            if math.isfinite(pr.cpu_target) and math.isfinite(e1) and e1 > 0:
                tt = np.geomspace(t1, max(pr.cpu_target, t1), 20)
                axj.plot(tt, e1 * np.sqrt(t1 / tt), color=col, ls="--", lw=1)
                axj.plot([pr.cpu_target], [target], color=col, marker="*", ms=8)
                ts.append(pr.cpu_target)
        axj.axhline(target, color="r", ls=":", label=f"target {target:g}")
        es.append(target)
        _log_axes(axj, ts, es)
        axj.set_xlabel("CPU s of the subsample (all points of the L)")
        axj.set_ylabel(ylabel)
        axj.legend(fontsize=7)
    fig.suptitle("Error of the chi_dis(dn_max) peak against run time (dashed: t^-1/2 to the target, *)")
    return _save(fig, out, "error_time.png")


def all_figures(a: Analysis, out: Path) -> tuple[list[str], list[str]]:
    """Write every figure the data allow; returns (file names, reasons for the ones skipped)."""
    out.mkdir(parents=True, exist_ok=True)
    made, skipped = [], []
    for dr in a.dims:
        for fn in (fig_order_parameters, fig_chi, fig_peak_fwhm, fig_collapse, fig_rc_ro, fig_stress_strain,
                   fig_single_samples):
            try:
                name = fn(a, dr, out)
            except Exception as e:  # noqa: BLE001 - a figure that cannot be drawn must not lose the report
                name = None
                skipped.append(f"{fn.__name__[4:]} (D={dr.dim}): {type(e).__name__}: {e}")
                continue
            if name:
                made.append(name)
            else:
                skipped.append(f"{fn.__name__[4:]} (D={dr.dim}): not enough data")
    try:
        made.extend(fig_snapshots(a, out))
    except Exception as e:  # noqa: BLE001 - as above
        skipped.append(f"snapshot: {type(e).__name__}: {e}")
    try:
        name = fig_error_time(a, out)
    except Exception as e:  # noqa: BLE001 - as above
        name = None
        skipped.append(f"error_time: {type(e).__name__}: {e}")
    if name:
        made.append(name)
    elif not any(t.startswith("error_time") for t in skipped):
        skipped.append("error_time: no L with 3 points, a located peak and recorded CPU time")
    return made, skipped
