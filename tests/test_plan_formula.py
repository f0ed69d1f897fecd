"""The planner's cost formula and refine windows pinned independently of the code that computes them: each
expected value is written out here from the formula of hpcepm/plan/costmodel.py's docstring and
docs/PLANNING.md section 4, so a factor on any one term (or a dropped margin) fails."""

from __future__ import annotations

import json
import math

import numpy as np
from synthetic import Scaling
from test_refine import _setup

from hpcepm.model import paths
from hpcepm.plan.calibrate import PACKAGED, load_model
from hpcepm.plan.costmodel import CostModel
from hpcepm.plan.counts import COUNTS, CountFit
from hpcepm.plan.machinefit import MachineFit
from hpcepm.plan.refine import refine
from hpcepm.plan.windows import WINDOW_FWHM

# hand-written calibration: constant counts, unit times u ~ L^2 (so log-log interpolation is exact)
COUNTS_HAND = {"triggers": 1000.0, "sparse_steps": 5000.0, "events": 90000.0, "fft_steps": 300.0,
               "sparse_events": 20000.0}
U128 = {"trigger": 1e-5, "sparse1": 2e-5, "site": 3e-6, "fft": 7e-4}  # at L = 128
LAM, TAU = 1.3, 4e-5


def _const_fit(value: float) -> CountFit:
    return CountFit(["1"], [math.log(value)], [[0.0]], (0.1, 0.7), 1e12, 1e11, 0.0, 0.0)


def _hand_model(counts=COUNTS_HAND, precision=None) -> CostModel:
    Ls = [64, 128, 256]
    units = {"1": {"2": {"L": Ls, **{k: [v * (L / 128) ** 2 for L in Ls] for k, v in U128.items()}}}}
    slowdown = {"procs": 4, "2": {"L": [64, 256], "factor": [1.6, 1.6]}}
    fits = {"2": {c: _const_fit(counts[c]) for c in COUNTS}}
    return CostModel(units, slowdown, [], {"2": MachineFit(lam=LAM, tau_T=TAU, rel_rms=0.0, k_extrap=0.0)},
                     {"standard/2": fits}, {"2": 0.2}, {}, precision or {})


def test_predict_is_the_docstring_formula_term_by_term():
    """t = lam s [u_T C_T + u_S C_S + u_E max(C_Esp - C_S, 0) + u_F C_F] + tau_T C_T, s = 1 + (F - 1)
    min(1, (busy - 1) / (P - 1)); each term checked through its share, so a factor on one term fails."""
    m = _hand_model()
    s = 1 + (1.6 - 1) * (3 - 1) / (4 - 1)  # busy 3 of P = 4
    C = COUNTS_HAND
    terms = {
        "triggers": LAM * s * 1e-5 * 1000.0 + TAU * 1000.0,
        "sparse_steps": LAM * s * 2e-5 * 5000.0,
        "sparse_events": LAM * s * 3e-6 * (20000.0 - 5000.0),
        "fft_steps": LAM * s * 7e-4 * 300.0,
    }
    t = sum(terms.values())
    pr = m.predict(2, 128, 0.4, 2.0, busy=3)
    assert math.isclose(pr.seconds, t, rel_tol=1e-12)
    assert math.isclose(t, 1.3 * (1 + 0.4) * (0.01 + 0.1 + 0.045 + 0.21) + 0.04, rel_tol=1e-12)
    for k, v in terms.items():
        assert math.isclose(pr.shares[k] * pr.seconds, v, rel_tol=1e-10), k
    for c in COUNTS:
        assert math.isclose(pr.counts[c], C[c], rel_tol=1e-12)
    # one busy core: no slow-down; L = 256: unit times x4
    assert math.isclose(m.predict(2, 128, 0.4, 2.0).seconds, LAM * 0.365 + 0.04, rel_tol=1e-12)
    assert math.isclose(m.predict(2, 256, 0.4, 2.0).seconds, LAM * 4 * 0.365 + 0.04, rel_tol=1e-12)
    # the sparse-events term never goes negative (C_Esp < C_S: 0)
    few = _hand_model({**COUNTS_HAND, "sparse_events": 100.0})
    pr = few.predict(2, 128, 0.4, 2.0)
    assert math.isclose(pr.seconds, LAM * (0.01 + 0.1 + 0.21) + 0.04, rel_tol=1e-12)
    assert pr.shares["sparse_events"] == 0.0
    # float32: t times the measured ratio p(D, L)
    ratio = {"L": [64, 256], "factor": [0.6, 0.6], "rel_se": [0.0, 0.0]}
    f32 = _hand_model(precision={"float32": {"2": ratio}})
    assert math.isclose(f32.predict(2, 128, 0.4, 2.0, precision="float32").seconds,
                        0.6 * (LAM * 0.365 + 0.04), rel_tol=1e-12)


def _loglog(x, xs, ys):
    lx, ly = np.log(xs), np.log(ys)
    i = min(max(int(np.searchsorted(lx, math.log(x))) - 1, 0), len(xs) - 2)
    return math.exp(ly[i] + (ly[i + 1] - ly[i]) / (lx[i + 1] - lx[i]) * (math.log(x) - lx[i]))


def _hand_count(f: dict, N: float, x: float) -> float:
    """ln C = sum coef * (1, lnN - lnN_mean, r, r^2, r (lnN - lnN_mean)), r = clamp(x) - 0.4, with the
    coefficients of the window (piece) whose lnN_mean is nearest to ln N, the first of two equally near."""
    f = min(f.get("pieces", [f]), key=lambda p: abs(p["lnN_mean"] - math.log(N)))
    xc = min(max(x, f["x_range"][0]), f["x_range"][1])
    r, ln = xc - 0.4, math.log(N) - f["lnN_mean"]
    col = {"1": 1.0, "lnN": ln, "r": r, "r2": r * r, "r_lnN": r * ln}
    return math.exp(sum(c * col[n] for n, c in zip(f["names"], f["coef"], strict=True)))


def test_packaged_calibration_prediction_recomputed_by_hand():
    """The packaged calibration's prediction at a few (D, L, R) (one of them the paper's 2D L = 4096),
    recomputed here from calibration.json's numbers alone."""
    d = json.loads(PACKAGED.read_text())
    m = CostModel.load(PACKAGED)
    for dim, L, x, busy in ((2, 4096, 0.3, 1), (2, 1024, 0.55, 2), (3, 96, 0.33, 1), (3, 164, 0.9, 2)):
        N = L**dim
        fits = d["counts"][f"standard/{dim}"]["2"]
        c = {k: _hand_count(fits[k], N, x) for k in COUNTS}
        tab = d["units"]["1"][str(dim)]
        u = {k: _loglog(L, tab["L"], tab[k]) for k in ("trigger", "sparse1", "site", "fft")}
        sd = d["slowdown"][str(dim)]
        F = float(np.interp(math.log(L), np.log(sd["L"]), sd["factor"]))
        s = 1 + (F - 1) * min(1.0, (busy - 1) / (d["slowdown"]["procs"] - 1))
        mf = d["machine"][str(dim)]
        t = mf["lam"] * s * (u["trigger"] * c["triggers"] + u["sparse1"] * c["sparse_steps"]
                             + u["site"] * max(c["sparse_events"] - c["sparse_steps"], 0.0)
                             + u["fft"] * c["fft_steps"]) + mf["tau_T"] * c["triggers"]
        if paths.chooses_lazy(dim, L, "float64"):  # the lazy / eager ratio: ln r linear in ln N
            row = d["paths"][str(dim)]["gamma_max"]
            t *= _hand_ratio(N, [v**dim for v in row["L"]], row["factor"])
        pr = m.predict(dim, L, x, 2.0, busy=busy)
        assert math.isclose(pr.seconds, t, rel_tol=1e-9), (dim, L, x, pr.seconds, t)


def _hand_ratio(N: float, Ns: list[float], r: list[float]) -> float:
    """r at N: one measured size, its value; below the first, the first's; else ln r linear in ln N on
    the segment of N, the last segment's line beyond the largest."""
    if len(Ns) == 1 or N <= Ns[0]:
        return r[0]
    i = next((k for k in range(len(Ns) - 1) if N <= Ns[k + 1]), len(Ns) - 2)
    s = math.log(r[i + 1] / r[i]) / math.log(Ns[i + 1] / Ns[i])
    return r[i] * (N / Ns[i]) ** s


def test_bracketed_window_keeps_its_rc_error_margin(tmp_path):
    """A bracketed L's window is R_c -+ (1.5 FWHM + 2 err(R_c)) (docs/PLANNING.md section 4), its low edge
    clamped to the first grid value > 0 (R > 0), and the refine grid fills all of it: every multiple of the
    step there has a point within half a step."""
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model, n=60, seed=3)  # few samples: err(R_c) is not small beside the step
    r = refine(job, [str(tmp_path / "syn.h5")], load_model([])[0], target=0.1)
    margins = []
    for L in (16, 32):
        w = next(w for w in r.windows if (w.dim, w.L) == (2, L))
        assert w.status == "bracketed"
        ex = WINDOW_FWHM * w.fwhm + 2 * w.x_c_err
        assert math.isclose(w.lo, w.x_c - ex if w.x_c - ex > 0 else w.step, abs_tol=1e-12)
        assert math.isclose(w.hi, w.x_c + ex, abs_tol=1e-12)
        assert (w.x_c - ex <= 0) == any("clamped" in m for m in w.messages)
        margins.append(2 * w.x_c_err / w.step)
        xs = [p.x for p in r.points[(2, L)]]
        for k in range(math.ceil(w.lo / w.step - 1e-9), math.floor(w.hi / w.step + 1e-9) + 1):
            if k > 0:
                assert min(abs(x - k * w.step) for x in xs) <= w.step / 2 + 1e-9, (L, k * w.step)
    assert max(margins) > 1.0  # the margin moves the window edge by more than a grid step somewhere


def test_predicted_window_keeps_both_margins(tmp_path):
    """An unscanned L: x_pred -+ (1.5 (FWHM + 2 sigma_FWHM) + 2 sigma(R_c)) (windows._predicted_window)."""
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model, Ls=(16, 32, 64), rows_Ls=(16, 32))
    r = refine(job, [str(tmp_path / "syn.h5")], load_model([])[0])
    w = next(w for w in r.windows if w.L == 64)
    assert w.status == "predicted" and w.x_c_err > 0
    ex = WINDOW_FWHM * (w.fwhm + 2 * w.fwhm_err) + 2 * w.x_c_err
    assert math.isclose(w.lo, w.x_c - ex, abs_tol=1e-12) and math.isclose(w.hi, w.x_c + ex, abs_tol=1e-12)
