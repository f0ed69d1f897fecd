"""hpcepm-analyze's numbers against computations done here, independently, from the result file; the
CSV tables against summary.json; the exponent conversions; --overshoot-z; the calibration of fit errors."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from synthetic import Scaling, overshoot_curves, scaling_rows, write_results

from hpcepm.analysis.scaling import powerlaw_fit, rc_fit
from hpcepm.cli.analyze import main

MODEL = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
LS = [16, 32, 64]
R_O = 0.45  # overshoot planted for R <= R_O


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("values")
    Rs = np.round(np.arange(0.3, 0.9001, 0.03), 4)
    rows, g = scaling_rows(MODEL, 2, LS, list(Rs), 200, np.random.default_rng(1), K=10)
    rows.sigma = overshoot_curves(rows.R, g, R_O, np.random.default_rng(2))
    rows.status[[0, 1, 5]] = [0, 2, 3]  # one point with a pending, a failed and a checkpointed sample
    path = d / "r.h5"
    write_results(path, rows, g)
    out = d / "report"
    assert main([str(path), "--out", str(out), "--bootstrap", "100", "--no-figures"]) == 0
    return path, out, json.loads((out / "summary.json").read_text())


def _file_points(path: Path) -> dict[tuple[int, int, float], dict]:
    """Per (D, L, R): the done samples' dn_max, dsig_max, cpu_s and the row counts, read with h5py."""
    with h5py.File(path, "r") as f:
        t, o = f["tasks"], f["obs"]
        dim, L, R, status, cpu = (t[k][:] for k in ("dim", "L", "R", "status", "cpu_s"))
        dn, ds = o["dn_max"][:], o["dsig_max"][:]
    out = {}
    for key in sorted(set(zip(dim.tolist(), L.tolist(), R.tolist(), strict=True))):
        sel = (dim == key[0]) & (L == key[1]) & (R == key[2])
        done = sel & (status == 1)
        out[key] = {"dn_max": dn[done], "dsig_max": ds[done], "cpu_s": float(cpu[done].sum()),
                    "n_total": int(sel.sum()), "n_done": int(done.sum())}
    return out


def test_point_statistics_equal_an_independent_computation_from_the_file(report):
    """<X>, SE = sqrt(Var/n), Var with ddof = 1, chi_dis = N Var, over the done rows only."""
    path, _, s = report
    want = _file_points(path)
    assert [(p["D"], p["L"], p["R"]) for p in s["points"]] == list(want)
    for p in s["points"]:
        w = want[(p["D"], p["L"], p["R"])]
        N = p["L"] ** p["D"]
        assert p["N"] == N and (p["n_done"], p["n_total"]) == (w["n_done"], w["n_total"])
        assert p["complete"] == (w["n_done"] == w["n_total"])
        assert p["cpu_s"] == pytest.approx(w["cpu_s"], rel=1e-12)
        for name in ("dn_max", "dsig_max"):
            x = w[name].astype(np.float64)
            n, mean = x.size, x.sum() / x.size
            var = ((x - mean) ** 2).sum() / (n - 1)
            assert p[f"{name}_mean"] == pytest.approx(mean, rel=1e-12, abs=1e-15)
            assert p[f"{name}_var"] == pytest.approx(var, rel=1e-10)
            assert p[f"{name}_se"] == pytest.approx(math.sqrt(var / n), rel=1e-10)
            assert p[f"chi_{name}"] == pytest.approx(N * var, rel=1e-10)
            # bootstrap error of chi_dis: near sqrt(2 / (n - 1)) chi for these Gaussian samples
            assert 0.5 < p[f"chi_{name}_err"] / (N * var * math.sqrt(2 / (n - 1))) < 1.6
    assert s["tasks"] == {"total": sum(w["n_total"] for w in want.values()),
                          "done": sum(w["n_done"] for w in want.values())}
    assert s["incomplete_points"] == ["D=2 L=16 R=0.3: 197/200 done"]


def _csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        return list(r.fieldnames or []), list(r)


def _same(cell: str, value) -> bool:
    if value is None:
        return cell == ""
    if isinstance(value, bool):
        return cell == str(value)
    if isinstance(value, (int, float)):
        return float(cell) == float(value)  # written with repr: exact round trip
    return cell == str(value)


@pytest.mark.parametrize(("name", "part"), [
    ("summary_points.csv", ("points",)), ("summary_per_L.csv", ("per_L",)),
    ("summary_cost_points.csv", ("cost", "points")), ("summary_cost_per_L.csv", ("cost", "per_L")),
])
def test_csv_tables_hold_the_summary_rows(report, name, part):
    """Each CSV has one header line, then one row per entry of its summary.json table with every scalar
    column, equal to the JSON value (undefined numbers are empty cells)."""
    _, out, s = report
    rows = s
    for k in part:
        rows = rows[k]
    head, got = _csv(out / name)
    keys = [k for k, v in rows[0].items() if not isinstance(v, dict)]
    assert head == keys
    assert len(got) == len(rows) > 0
    for g, r in zip(got, rows, strict=True):
        for k in keys:
            assert _same(g[k], r[k]), (name, k, g[k], r[k])
    if name == "summary_points.csv":
        assert len(got) == len(LS) * 21 and {"chi_dn_max", "chi_dn_max_err", "dsig_max_se"} <= set(head)
    if name == "summary_per_L.csv":
        assert [int(g["L"]) for g in got] == LS and "dn_max_x_c" in head


def test_exponents_in_paper_variables(report):
    """gammabar/nu = D a and nu = 1 / (D c), err(nu) = err(c) / (D c^2), for the power-law fits and the
    collapse; the planted a = 0.5, c = 0.25 in 2D give gammabar/nu = 1 and nu = 2."""
    _, _, s = report
    e = s["exponents"]["D2"]["dn_max"]
    pf, ff, col = e["peak_fit"], e["fwhm_fit"], e["collapse"]
    assert pf["gammabar_over_nu"] == pytest.approx(2 * pf["a"], rel=1e-12)
    assert pf["gammabar_over_nu_err"] == pytest.approx(2 * pf["a_err"], rel=1e-12)
    assert ff["nu"] == pytest.approx(1 / (2 * ff["c"]), rel=1e-12)
    assert ff["nu_err"] == pytest.approx(ff["c_err"] / (2 * ff["c"] ** 2), rel=1e-12)
    assert col["gammabar_over_nu"] == pytest.approx(2 * col["a"], rel=1e-12)
    assert col["nu"] == pytest.approx(1 / (2 * col["c"]), rel=1e-12)
    assert col["nu_err"] == pytest.approx(col["c_err"] / (2 * col["c"] ** 2), rel=1e-12)
    # Three L values: the FWHM fit is loose, the collapse much tighter. The errors depend on the
    # bootstrap seed (B = 100; the collapse's replicates are re-optimized collapses, heavy-tailed): over
    # seeds 0..31 the peak fit's gammabar/nu error is 0.10 .. 0.15, the FWHM fit's nu error 0.99 .. 1.40,
    # the collapse's gammabar/nu error 0.044 .. 0.093 and its nu error 0.18 .. 0.43 (0.23 at seed 0, the
    # one used here), each value within 1.02 errors of the planted one. The bounds are 1.5 times the
    # largest error over those seeds, and the collapse's nu error is under half the FWHM fit's for each
    # seed (at most 0.32 of it), so no bound holds only for a lucky seed.
    for g, dg, want, bound in ((pf["gammabar_over_nu"], pf["gammabar_over_nu_err"], 1.0, 0.23),
                               (ff["nu"], ff["nu_err"], 2.0, 2.1),
                               (col["gammabar_over_nu"], col["gammabar_over_nu_err"], 1.0, 0.14),
                               (col["nu"], col["nu_err"], 2.0, 0.65)):
        assert abs(g - want) < 3 * dg and 0 < dg < bound, (g, dg, want)
    assert col["nu_err"] < 0.5 * ff["nu_err"], (col["nu_err"], ff["nu_err"])


def test_width_exponent_from_fwhm_in_r(report):
    """exponents.fwhm_r_fit is the power-law fit of per_L *_fwhm_r (errors *_fwhm_r_err) against N, with
    nu = 1/(D c) (the reported width exponent); fwhm_fit, the FWHM in R, beside it."""
    _, _, s = report
    for name in ("dn_max", "dsig_max"):
        e = s["exponents"]["D2"][name]
        N = np.array([r["N"] for r in s["per_L"]], dtype=float)
        for key, col in (("fwhm_r_fit", "fwhm_r"), ("fwhm_fit", "fwhm")):
            f = powerlaw_fit(N, np.array([r[f"{name}_{col}"] for r in s["per_L"]], dtype=float),
                             np.array([r[f"{name}_{col}_err"] for r in s["per_L"]], dtype=float))
            got = e[key]
            assert got["c"] == pytest.approx(-f.params["s"], rel=1e-12) and got["n_L"] == len(LS)
            assert got["c_err"] == pytest.approx(f.errors["s"], rel=1e-12)
            assert got["nu"] == pytest.approx(1 / (2 * got["c"]), rel=1e-12)
            assert got["nu_err"] == pytest.approx(got["c_err"] / (2 * got["c"] ** 2), rel=1e-12)
        for r in s["per_L"]:  # the planted FWHM_r = 2 N^-c; in R it is about R_c(L) times that
            assert abs(r[f"{name}_fwhm_r"] - float(MODEL.fwhm_r(r["N"]))) < 3 * r[f"{name}_fwhm_r_err"]
            assert r[f"{name}_fwhm_r_err_bracketed"] <= r[f"{name}_fwhm_r_err"] + 1e-15


def test_x_c_three_ways_per_L(report):
    """Per L: *_x_argmax is the grid R of the largest chi_dis among that L's points; *_x_c the parabola
    vertex; *_x_c_adjusted the x_c(L) of the collapse with x_c(L) adjusted (collapse_adjusted_x_c)."""
    _, _, s = report
    for name in ("dn_max", "dsig_max"):
        adjusted = {row["L"]: row for row in s["exponents"]["D2"][name]["collapse_adjusted_x_c"]["x_c_per_L"]}
        assert sorted(adjusted) == LS
        for r in s["per_L"]:
            pts = [p for p in s["points"] if p["L"] == r["L"] and p[f"chi_{name}"] is not None]
            best = max(pts, key=lambda p: p[f"chi_{name}"])
            assert r[f"{name}_x_argmax"] == best["R"]
            assert 0 < r[f"{name}_x_argmax_err"] < 0.1
            assert r[f"{name}_x_c_adjusted"] == adjusted[r["L"]]["x_c"]
            assert r[f"{name}_x_c_adjusted_err"] == adjusted[r["L"]]["x_c_err"]
            Rc = float(MODEL.Rc(r["N"]))
            assert abs(r[f"{name}_x_c"] - Rc) < 3 * r[f"{name}_x_c_err"]
            assert abs(r[f"{name}_x_c_adjusted"] - Rc) < 3 * r[f"{name}_x_c_adjusted_err"] + 1e-3
            # chi_dis noise (7% per point) moves the grid maximum, a step (0.03) or two from the vertex
            assert abs(r[f"{name}_x_argmax"] - r[f"{name}_x_c"]) <= 2 * 0.03 + 1e-12
        # the three are different numbers: the grid point, the vertex between grid points, the fit
        assert any(r[f"{name}_x_argmax"] != r[f"{name}_x_c"] != r[f"{name}_x_c_adjusted"] for r in s["per_L"])


def test_overshoot_z_sets_the_threshold(report, tmp_path):
    """--overshoot-z Z: a point overshoots iff its overshoot exceeds Z standard errors; recorded in the
    options; a larger Z never adds overshooting points."""
    path, _, s3 = report
    runs = {3.0: s3}
    for z in (0.0, 1e4):
        out = tmp_path / f"z{z:g}"
        assert main([str(path), "--out", str(out), "--bootstrap", "20", "--no-figures",
                     "--overshoot-z", f"{z:g}"]) == 0
        runs[z] = json.loads((out / "summary.json").read_text())
    flagged = {}
    for z, s in runs.items():
        assert s["options"]["overshoot_z"] == z
        for p in s["points"]:
            if p["overshoot"] is not None:
                assert p["overshoots"] == (p["overshoot"] > z * p["overshoot_se"]), (z, p)
        flagged[z] = {(p["L"], p["R"]) for p in s["points"] if p["overshoots"]}
    assert flagged[1e4] == set() and flagged[3.0] <= flagged[0.0]
    assert {(L, R) for L, R in flagged[3.0]} >= {(L, R) for L in LS for R in (0.3, 0.33, 0.36, 0.39, 0.42)}
    assert len(flagged[0.0]) > len(flagged[3.0])  # flat curves overshoot by noise about half the time


# ---- calibration of the fit errors on many replicates ------------------------------------------------


def _pulls(fit, truth: dict[str, float], make, reps: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(11)
    out: dict[str, list[float]] = {k: [] for k in truth}
    for _ in range(reps):
        f = fit(*make(rng))
        assert f.ok
        for k, v in truth.items():
            out[k].append((f.params[k] - v) / f.errors[k])
    return {k: np.array(v) for k, v in out.items()}


def test_powerlaw_fit_errors_are_calibrated():
    """y = 2 N^0.4 (1 + 0.05 z) at 5 sizes, errors 5 %: over 400 replicates the pulls of s have mean ~0
    and spread ~1 (a bit below 1: errors are inflated by sqrt(chi2/dof) when that exceeds 1)."""
    N = np.array([64.0, 256, 1024, 4096, 16384])

    def make(rng):
        y = 2 * N**0.4 * (1 + 0.05 * rng.standard_normal(N.size))
        return N, y, 0.05 * 2 * N**0.4

    p = _pulls(powerlaw_fit, {"s": 0.4}, make, 400)["s"]
    assert abs(p.mean()) < 0.15 and 0.75 < p.std() < 1.1, (p.mean(), p.std())


def test_rc_fit_errors_are_calibrated():
    """x_c = 0.6 - 2 N^-0.5 + 0.002 z at 6 sizes: over 200 replicates the pulls of x_inf and b have
    spread ~1 (not 3 times smaller or larger), and the errors themselves are as small as the data allow."""
    N = np.array([16.0, 32, 64, 128, 256, 512]) ** 2

    def make(rng):
        return N, 0.6 - 2 * N**-0.5 + 0.002 * rng.standard_normal(N.size), np.full(N.size, 0.002)

    p = _pulls(rc_fit, {"x_inf": 0.6, "b": 0.5}, make, 200)
    for k, v in p.items():
        assert abs(np.median(v)) < 0.3 and 0.6 < np.std(v) < 1.3, (k, np.median(v), np.std(v))


def test_residuals_above_tolerance_are_flagged(tmp_path):
    """Per point: the largest residual_mean_stress and residual_line_means over its done samples
    (`residual_*_max`); `residual_flag` iff one exceeds stats.RESIDUAL_TOLERANCE (1e-4), and a note in
    report.md names the worst point. A value on a sample that is not done does not count."""
    from hpcepm.analysis.stats import RESIDUAL_TOLERANCE

    rows, g = scaling_rows(MODEL, 2, [16], [0.3, 0.5, 0.7], 6, np.random.default_rng(4), K=4)
    T = rows.R.size
    mean, line = np.full(T, 1e-15), np.full(T, 2e-15)
    mean[(rows.R == 0.5) & (rows.sample == 2)] = 3e-4  # one drifted sample at R = 0.5
    line[(rows.R == 0.7) & (rows.sample == 0)] = 0.9 * RESIDUAL_TOLERANCE  # below the tolerance
    pending = (rows.R == 0.3) & (rows.sample == 1)
    rows.status[pending] = 0
    mean[pending] = 1.0  # a pending row's value never counts
    rows.extra = {"residual_mean_stress": mean, "residual_line_means": line}
    write_results(tmp_path / "r.h5", rows, g)
    out = tmp_path / "rep"
    assert main([str(tmp_path / "r.h5"), "--out", str(out), "--bootstrap", "20", "--no-figures"]) == 0
    pts = {p["R"]: p for p in json.loads((out / "summary.json").read_text())["points"]}
    assert [pts[R]["residual_flag"] for R in (0.3, 0.5, 0.7)] == [False, True, False]
    assert pts[0.5]["residual_mean_stress_max"] == 3e-4 and pts[0.3]["residual_mean_stress_max"] == 1e-15
    assert pts[0.7]["residual_line_means_max"] == 0.9 * RESIDUAL_TOLERANCE
    assert "1 point(s) have end-of-run invariant residuals above 0.0001" in (out / "report.md").read_text()
    assert "x=0.5" in (out / "report.md").read_text()
