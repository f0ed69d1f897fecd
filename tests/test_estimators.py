"""The estimators of the analysis that the paper's claims rest on: R_o, nu (from the FWHM in r), the collapse
with x_c(L) adjusted, the censored peak bootstrap and the error-against-run-time projections."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from synthetic import Scaling, grid, overshoot_curves, plain_curves, scaling_rows, window_rows, write_results

from hpcepm.analysis.cost import MIN_SAMPLES_RELIABLE, project, unreliable_reason
from hpcepm.analysis.overshoot import (
    crossing_from_above,
    onset_crossing,
    onset_from_above,
    overshoot,
    overshoot_onset,
    overshoot_replicates,
    zero_crossing,
)
from hpcepm.analysis.peaks import PEAK_FLAG_FRACTION, peak_with_errors
from hpcepm.analysis.pipeline import STOPPED_REASON, Options, analyze
from hpcepm.analysis.reader import read_results
from hpcepm.analysis.scaling import powerlaw_fit
from hpcepm.cli.analyze import main

RS = np.round(np.arange(0.30, 0.6001, 0.025), 4)


def _ramp_curves(R: float, n: int, rng: np.random.Generator) -> np.ndarray:
    # A bump at gamma = 0.2 of height 0.5 (0.5 - R): the mean curve overshoots its plateau for R < ~0.36.
    g = grid(20)
    bump = np.exp(-0.5 * ((g - 0.2) / 0.05) ** 2)
    return plain_curves(n, g, rng, noise=0.03) + 0.5 * max(0.0, 0.5 - R) * bump[None, :]


def _onsets(curves: dict[float, np.ndarray], n: int, B: int = 500):
    """(zero crossing from small x, significance bracket, R_o from large x) of the curves' first n samples."""
    ovs = [overshoot(curves[R][:n]) for R in RS]
    reps = np.stack([overshoot_replicates(curves[R][:n], B, np.random.default_rng(100 + j))
                     for j, R in enumerate(RS)], axis=1)
    amp = np.array([o.size for o in ovs])
    cr = onset_crossing(RS, amp, reps)
    down = onset_from_above(RS, amp, np.array([o.se for o in ovs]), reps)
    return cr, overshoot_onset(RS, np.array([o.overshoots for o in ovs])), down


def test_overshoot_onset_is_zero_crossing_of_O():
    # Convention: x_o = x_{j-1} + (x_j - x_{j-1}) O_{j-1} / (O_{j-1} - O_j) at the first O_j <= 0.
    x = np.array([0.1, 0.2, 0.3, 0.4])
    assert zero_crossing(x, np.array([0.3, 0.1, -0.1, 0.05]))[0] == pytest.approx(0.25, abs=1e-15)
    assert "below" in zero_crossing(x, np.array([-0.1, 0.1, 0.1, 0.1]))[1]
    assert "above" in zero_crossing(x, np.array([0.3, 0.2, 0.1, 0.05]))[1]


def test_R_o_does_not_move_when_samples_are_halved():
    # 400 samples per R, then the first 200: the zero crossing stays within its error.
    curves = {R: _ramp_curves(R, 400, np.random.default_rng(int(R * 1000))) for R in RS}
    full, _, full_down = _onsets(curves, 400)
    half, _, half_down = _onsets(curves, 200)
    for f, h in ((full, half), (full_down, half_down)):
        assert f.reason == h.reason == ""
        assert 0.33 < f.x_o < 0.40  # the planted overshoot vanishes at R ~ 0.36
        assert abs(h.x_o - f.x_o) <= h.err
        assert h.err > 0 and h.boot_undefined < 0.05


def test_R_o_has_no_drift_with_sample_count_the_significance_rule_has():
    # Over 10 campaigns, 400 samples against the first 50: the significance rule (largest R with O > 3 SE)
    # moves down by about a grid step (0.025) as SE grows; neither zero crossing (from small R; from large R
    # above that significant R, the reported R_o) moves beyond its noise.
    drift_sig, drift = [], {"up": [], "down": []}
    err: dict[str, list[float]] = {"up": [], "down": []}
    for seed in range(10):
        curves = {R: _ramp_curves(R, 400, np.random.default_rng(seed * 7919 + int(R * 1000))) for R in RS}
        full, sig_full, full_down = _onsets(curves, 400, B=200)
        few, sig_few, few_down = _onsets(curves, 50, B=200)
        drift_sig.append(sig_few.x_o - sig_full.x_o)
        for k, (a, b) in (("up", (full, few)), ("down", (full_down, few_down))):
            drift[k].append(b.x_o - a.x_o)
            err[k].append(b.err)
    assert np.mean(drift_sig) <= -0.0125
    for k in drift:
        assert abs(np.mean(drift[k])) <= 2 * np.std(drift[k]) / np.sqrt(10), k
        assert abs(np.mean(drift[k])) < 0.5 * np.mean(err[k]), k


def test_R_o_from_above_bootstrap_keeps_the_datas_significant_point():
    # The replicates keep the data's x_s = 0.5 (index 4) and take the first zero of their own O above it,
    # none where their O at x_s is <= 0; the significance is not re-tested on them.
    x = np.round(np.arange(0.1, 0.85, 0.1), 10)
    amp = np.array([0.5, 0.3, -0.1, 0.4, 0.2, -0.2, 0.03, -0.1])
    se = np.full(x.size, 0.03)
    boot = amp[None, :] + 0.08 * np.random.default_rng(4).standard_normal((300, x.size))
    cr = onset_from_above(x, amp, se, boot, 3.0)

    def above_x_s(o: np.ndarray) -> float:
        if o[4] <= 0:
            return math.nan
        j = next((k for k in range(5, x.size) if o[k] <= 0), None)
        return math.nan if j is None else x[j - 1] + (x[j] - x[j - 1]) * o[j - 1] / (o[j - 1] - o[j])

    each = np.array([above_x_s(b) for b in boot])
    ok = np.isfinite(each)
    assert cr.x_o == pytest.approx(0.55, abs=1e-14) and cr.reason == "" and cr.note == ""
    assert cr.err == pytest.approx(np.std(each[ok], ddof=1), rel=1e-12)
    assert cr.boot_undefined == pytest.approx(1 - ok.mean(), abs=1e-15) and cr.boot_undefined > 0
    # Re-testing the significance on replicates would move x_s to 0.7 wherever noise lifts O = 0.03 there
    # above 3 SE = 0.09 (a quarter of them here), and the spread with it; this rule does not.
    retest = np.array([crossing_from_above(x, b, se, 3.0)[0] for b in boot])
    assert np.nanstd(retest) > 3 * cr.err
    # Scanned x that could not be judged (every scanned x passed in all_x) inside the crossing's interval
    # are named in the note; the value is the interpolation across them.
    spanned = onset_from_above(x, amp, se, boot, 3.0, np.sort(np.append(x, 0.55)))
    assert spanned.x_o == cr.x_o and "across 1 point(s) that could not be judged" in spanned.note


def test_R_o_scan_leaves_out_stopped_points(tmp_path):
    # R = 0.3..0.8 (step 0.05), a bump (O > 0) at R = 0.3, 0.35, 0.45, elsewhere curves still rising at the
    # plateau (O < 0, not noise around 0): O crosses zero three times. The samples of R = 0.5 and 0.3
    # stopped once Delta n_max was final (obs/stop = 1): their overshoot is unavailable and both scans run
    # over the other points. From large R: x_s = 0.45, the crossing between 0.45 and 0.55, across the
    # unjudged 0.5; from small R: between 0.35 and 0.4.
    Rs = list(np.round(np.arange(0.3, 0.8001, 0.05), 4))
    rows, g = scaling_rows(Scaling(), 2, [8], Rs, 24, np.random.default_rng(3), K=20)
    bumped = np.isin(rows.R, [0.3, 0.35, 0.45])
    rows.sigma = overshoot_curves(np.where(bumped, 0.0, 1.0), g, 0.5, np.random.default_rng(4), noise=0.005)
    rows.sigma += np.where(bumped[:, None], 0.0, 0.1 * g[None, :])
    rows.extra["stop"] = np.where(np.isin(rows.R, [0.3, 0.5]), 1, 0)
    write_results(tmp_path / "r.h5", rows, g)
    a = analyze(read_results([tmp_path / "r.h5"]), Options(bootstrap=100, seed=0))
    lr = a.dims[0].Ls[0]
    pairs = list(zip(lr.points, lr.overshoots, strict=True))
    assert [p.x for p, o in pairs if o.reason == STOPPED_REASON] == [0.3, 0.5]
    judged = [o for _, o in pairs if not o.reason]
    xj = np.array([p.x for p, o in pairs if not o.reason])
    amp, se = np.array([o.size for o in judged]), np.array([o.se for o in judged])
    assert list(amp > 3 * se) == [True, False, True] + [False] * 6
    want, _ = crossing_from_above(xj, amp, se)
    assert 0.45 < lr.crossing.x_o < 0.55 and lr.crossing.x_o == pytest.approx(want, abs=1e-15)
    assert "across 1 point(s) that could not be judged" in lr.crossing.note
    assert lr.onset.x_o == 0.45 and lr.onset.x_upper == 0.55  # the bracket skips the unjudged 0.5 too
    assert 0.35 < lr.crossing_upward.x_o < 0.4 and lr.crossing_upward.note == ""
    assert lr.crossing.err > 0 and lr.crossing_upward.err > 0


def test_fwhm_in_r_recovers_nu_the_fwhm_in_R_does_not(tmp_path):
    """2D, the paper's R_c(N) = 0.35 - 0.61 N^-0.14 (0.221 at L = 256, 0.291 at L = 4096), nu = 3: FWHM_r =
    2 N^-c with c = 1/(D nu) = 1/6 exactly, FWHM in R = R_c(N) 2 w / (1 - w^2), w = N^-c, which the drift of
    R_c(N) bends to N^-0.121 (nu = 4.12 from the exact widths). Windows u = r N^c in [-3, 3], 1600 samples."""
    model = Scaling(a=0.5, c=1 / 6, Rc_inf=0.35, A=0.61, b=0.14)
    Ls = [256, 512, 1024, 2048, 4096]
    rows, g = window_rows(model, 2, Ls, np.linspace(-3, 3, 25), 1600, np.random.default_rng(0))
    write_results(tmp_path / "r.h5", rows, g)
    out = tmp_path / "rep"
    assert main([str(tmp_path / "r.h5"), "--out", str(out), "--bootstrap", "200", "--no-figures"]) == 0
    s = json.loads((out / "summary.json").read_text())
    e = s["exponents"]["D2"]["dn_max"]
    r_fit, R_fit = e["fwhm_r_fit"], e["fwhm_fit"]
    N = np.array([L**2 for L in Ls], dtype=float)
    exact_R = powerlaw_fit(N, model.fwhm(N), 1e-3 * model.fwhm(N))
    nu_R_exact = -1 / (2 * exact_R.params["s"])
    assert nu_R_exact == pytest.approx(4.12, abs=0.01)
    # measured: nu = 2.93 +- 0.13 from the FWHM in r, 4.14 +- 0.27 from the FWHM in R
    assert abs(r_fit["nu"] - 3.0) < 2 * r_fit["nu_err"] and 0.05 < r_fit["nu_err"] < 0.3
    assert abs(R_fit["nu"] - 3.0) > 3 * R_fit["nu_err"]
    assert abs(R_fit["nu"] - nu_R_exact) < 2 * R_fit["nu_err"]  # it measures its biased law well
    for row in s["per_L"]:
        N_L = row["N"]
        assert abs(row["dn_max_fwhm_r"] - float(model.fwhm_r(N_L))) < 3 * row["dn_max_fwhm_r_err"]
        assert abs(row["dn_max_fwhm"] - float(model.fwhm(N_L))) < 3 * row["dn_max_fwhm_err"]
        assert row["dn_max_fwhm_r_err"] / row["dn_max_fwhm_r"] < 0.05


def test_nu_from_shift_exponent_and_both_collapses(tmp_path):
    # x_c(N) = x_inf - A N^-b = x_inf - A L^-(D b): nu = 1/(D b), err = err(b) / (D b^2).
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    rows, g = scaling_rows(model, 2, [16, 32, 64, 128], list(np.round(np.arange(0.3, 0.9001, 0.02), 4)), 300,
                           np.random.default_rng(5), K=4)
    write_results(tmp_path / "r.h5", rows, g)
    out = tmp_path / "rep"
    assert main([str(tmp_path / "r.h5"), "--out", str(out), "--bootstrap", "100", "--no-figures"]) == 0
    e = json.loads((out / "summary.json").read_text())["exponents"]["D2"]["dn_max"]
    fit = e["x_c_fit"]
    assert fit["nu"] == pytest.approx(1.0 / (2 * fit["b"]), rel=1e-12)
    assert fit["nu_err"] == pytest.approx(fit["b_err"] / (2 * fit["b"] ** 2), rel=1e-12)
    adj = e["collapse_adjusted_x_c"]
    assert adj["reason"] == "" and len(adj["x_c_per_L"]) == 4
    for row in adj["x_c_per_L"]:  # the adjusted x_c(L) land on the model's R_c(L)
        assert abs(row["x_c"] - float(model.Rc(row["N"]))) < 3 * row["x_c_err"] + 1e-3
    assert abs(adj["c"] - 0.25) < 3 * adj["c_err"] and abs(adj["a"] - 0.5) < 3 * adj["a_err"]
    assert e["collapse"]["reason"] == ""
    md = (out / "report.md").read_text()
    assert "nu = 1/(D b)" in md and "adjusted" in md


def test_peak_bootstrap_counts_and_censors_unbracketed_replicates():
    # A peak one grid step from the scan's end: many replicates put their maximum at the end. They are
    # counted, flagged and kept at the end x, which widens the error over the bracketed-only one.
    x = np.linspace(0.1, 0.5, 9)
    chi = 10.0 / (1.0 + ((x - 0.46) / 0.08) ** 2)
    rng = np.random.default_rng(0)
    boot = chi[None, :] * (1.0 + 0.15 * rng.standard_normal((400, x.size)))
    ps = peak_with_errors(x, chi, boot)
    assert math.isfinite(ps.peak.x_c)
    assert ps.unbracketed == pytest.approx(np.mean(np.argmax(boot, axis=1) == x.size - 1), abs=1e-12)
    assert ps.unbracketed > PEAK_FLAG_FRACTION and "no bracketed peak" in ps.flag
    assert ps.x_c_err > ps.x_c_err_bracketed


def test_projection_uses_t_half_law_and_measured_slope():
    # t_target = t (e/E)^2; with the measured slope s: t (e/E)^(-1/s).
    half, measured = project(10.0, 0.2, 0.05, -0.4)
    assert half == pytest.approx(10.0 * 16.0, rel=1e-14)
    assert measured == pytest.approx(10.0 * 4.0 ** 2.5, rel=1e-14)
    assert math.isnan(project(10.0, 0.2, 0.05, 0.1)[1])  # a rising error gives no slope projection
    assert f"< {MIN_SAMPLES_RELIABLE}" in unreliable_reason(60, -0.5)
    assert "slope" in unreliable_reason(500, -0.1) and unreliable_reason(500, -0.55) == ""


def test_peak_error_projection_per_L(tmp_path):
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    rows, g = scaling_rows(model, 2, [16, 32], list(np.round(np.arange(0.3, 0.9001, 0.03), 4)), 60,
                           np.random.default_rng(1), K=4)
    write_results(tmp_path / "r.h5", rows, g)
    a = analyze(read_results([tmp_path / "r.h5"]), Options(bootstrap=100, seed=0))
    for lr in a.dims[0].Ls:
        pk = lr.peak_cost
        assert pk is not None and pk.fractions[-1] == 1.0 and np.all(np.diff(pk.cpu_f) > 0)
        assert pk.cpu_s == pytest.approx(sum(p.cpu_s for p in lr.points), rel=1e-12)
        for pr in (pk.height, pk.x_c):
            assert pr.cpu_target == pytest.approx(pk.cpu_s * (pr.err / pr.target) ** 2, rel=1e-12)
            assert f"n = 60 < {MIN_SAMPLES_RELIABLE}" in pr.unreliable
        assert pk.height.err == pytest.approx(lr.peaks["dn_max"].height_err / lr.peaks["dn_max"].peak.height,
                                              rel=0.5)
    assert all(pc.unreliable for pc in a.costs)  # 60 samples per point: every projection is flagged
