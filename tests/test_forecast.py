"""The error forecast of --plan (hpcepm/plan/forecast.py, issue 26): made from a pilot, it predicts the
bootstrap errors a second, independent campaign with more samples measures; it flags an R_o that a job
cannot measure, with the fix computed; the report's headline and the plan share one estimate of the
samples an error needs (analysis/samples.py)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mpi_helpers import env

from hpcepm.analysis import headline
from hpcepm.analysis.samples import samples_for, scaled_error
from hpcepm.cli.campaign import main as campaign_main
from hpcepm.job.jobfile import load_job
from hpcepm.plan.forecast import (
    FALLBACK_NU,
    TARGETS,
    Measured,
    forecast_for,
    format_number,
    measure,
    measured_at,
)

REPO = Path(__file__).resolve().parents[1]

# 2D L = 64 across the chi_dis peak (R_c ~ 0.20, FWHM ~ 0.17) and the overshoot onset (R_o ~ 0.345), full
# curves everywhere (R_o needs them). Smaller lattices are outside the forecast's regime: at L = 16 the
# peak is too broad to bracket in R <= 0.7 (right crossing missing at 160 samples); at L = 32 the peak's
# flat top makes the bootstrap error of R_c itself scatter by a factor ~1.8 between independent
# campaigns (0.0099 / 0.0138 / 0.0063 at 80 / 240 / 400 samples: c_rc 0.68 / 0.94 / 0.53).
JOB = """
name: {name}
seed: {seed}
gamma_max: 2.0
dgamma: 0.02
output: {name}.h5
ensembles:
  - {{dim: 2, L: 64, R: {{start: 0.1, stop: 0.5, step: 0.025}}, samples: {n}}}
"""
PILOT_N, JOB_N = 60, 200
# The forecast must match the second campaign's bootstrap error within FACTOR; for R_c and R_o within
# FACTOR_SCATTER: at 2D L = 64 with 200 samples those bootstrap errors themselves scatter by ~2x between
# independent campaigns of the same job (measured, seeds 2612261 / 7202: R_c 0.0086 / 0.0047, R_o 0.0095 /
# 0.020; the height 0.066 / 0.075 relative), so no forecast can meet 1.5 for them at this size.
FACTOR = {"peak height": 1.5, "R_c(L)": 2.5, "R_o(L)": 2.5}


def _campaign(d: Path, name: str, seed: int, n: int) -> Path:
    job = d / f"{name}.yaml"
    job.write_text(JOB.format(name=name, seed=seed, n=n))
    r = subprocess.run([sys.executable, "-m", "hpcepm.cli.campaign", str(job)], cwd=d, env=env(),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return job


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    d = tmp_path_factory.mktemp("forecast")
    _campaign(d, "pilot", 7101, PILOT_N)
    job = _campaign(d, "second", 7202, JOB_N)
    return d / "pilot.h5", job, d / "second.h5"


def test_samples_for_is_the_headlines_estimate():
    """error ~ 1/sqrt(n), one home: the headline's fix asks analysis.samples; scaling an error to n' and
    asking the samples for it back round-trips."""
    assert headline.samples_for is samples_for
    assert samples_for(40, 0.04, 0.01) == 640
    assert math.isclose(scaled_error(0.04, 40, 640), 0.01)
    assert samples_for(160, scaled_error(0.04, 40, 160), 0.01) == 640
    assert samples_for(0, 0.1, 0.01) is None and math.isnan(scaled_error(0.1, 0, 10))


@pytest.mark.slow
def test_measured_at_extrapolation_convention():
    """forecast.measured_at (what --plan's forecast and --refine's sizing both ask): an L the table measured
    is its own; another L takes L_top's (the largest measured) with h(L) = h(L_top) (L / L_top)^(-1/nu)
    x_c(L) / x_c(L_top), x_c(L) = the paper's R_c(N) (else x_c(L_top), nu = FALLBACK_NU), s_D(L) =
    s_D(L_top) (L / L_top)^(-a) and slope(L) = slope(L_top) (L / L_top)^(-b), a and b fitted over the
    measured L, each rule said once; nothing of a D: None. format_number: 3 significant digits, a dash
    where there is no number."""
    from hpcepm.analysis import paper

    def m(L, xc, h, sD, slope):
        return Measured(2, L, n_pk=50, x_c=xc, x_c_err=0.01, height=10.0, height_err=1.0, h_left=h,
                        h_right=2 * h, c_rc=0.5, c_h=0.7, c_chi=0.9, n_full=40, s_D=sD, slope=slope,
                        x_o=0.34, x_o_err=0.01, x_o_from="crossing", c_o=1.2)

    table = {(2, 32): m(32, 0.20, 0.08, 0.40, 2.0), (2, 64): m(64, 0.21, 0.06, 0.25, 1.6)}
    own = measured_at(table, 2, 64)
    for k in ("x_c", "x_c_err", "height", "height_err", "h_left", "h_right", "c_rc", "c_h", "c_chi", "n_pk",
              "s_D", "slope", "x_o", "x_o_err", "c_o", "x_o_from"):
        assert getattr(own, k) == getattr(table[(2, 64)], k), k
    assert measured_at(table, 3, 64) is None
    a, b = math.log(0.40 / 0.25) / math.log(2), math.log(2.0 / 1.6) / math.log(2)
    rules: list[str] = []
    got = measured_at(table, 2, 256, None, None, rules)
    scale = 4 ** (-1 / FALLBACK_NU)
    assert got.x_c == 0.21 and math.isclose(got.h_left, 0.06 * scale)
    assert math.isclose(got.h_right, 0.12 * scale)
    assert (got.c_rc, got.c_h, got.c_chi) == (0.5, 0.7, 0.9)
    assert math.isclose(got.s_D, 0.25 * 4 ** (-a)) and math.isclose(got.slope, 1.6 * 4 ** (-b))
    assert got.x_o == 0.34 and got.c_o == 1.2
    assert len(rules) == 2 and all(r.startswith("2D|256|") for r in rules), rules
    pd = paper.for_variant("standard").dims[2]
    got = measured_at(table, 2, 256, pd)
    xc = float(pd.rc(256**2))
    assert math.isclose(got.x_c, xc)
    assert math.isclose(got.h_left, 0.06 * 4 ** (-1 / pd.nu.value) * xc / 0.21)
    assert format_number(0.123456) == "0.123" and format_number(1234.5, 4) == "1234"
    assert format_number(float("nan")) == format_number(float("inf")) == "—"


def test_forecast_from_a_pilot_predicts_the_second_campaigns_errors(campaigns):
    """Forecast made from a 60-sample pilot, for a job with 200 samples at other seeds: the second
    campaign's measured bootstrap error of the peak height lies within a factor 1.5 of the forecast, those
    of R_c(L) and R_o(L) within their own campaign-to-campaign scatter (FACTOR)."""
    pilot, job_path, second = campaigns
    fc = forecast_for(load_job(job_path), [str(pilot)])
    assert fc.source.startswith("pilot ")
    _, meas = measure([str(second)])
    checked = []
    for it in fc.items:
        m = meas[(it.dim, it.L)]
        got = {"R_c(L)": m.x_c_err, "peak height": m.height_err / m.height,
               "R_o(L)": m.x_o_err}.get(it.quantity)
        if got is None:
            continue
        assert it.status in ("ok", "above target"), (it.quantity, it.L, it.note)
        assert it.n == JOB_N
        ratio = got / it.error
        checked.append((it.quantity, it.L, round(ratio, 2)))
        f = FACTOR[it.quantity]
        assert 1 / f <= ratio <= f, (it.quantity, it.L, it.error, got)
    assert len(checked) == 3, checked


def _ro(job_path: Path, L: int):
    fc = forecast_for(load_job(job_path))
    return next(i for i in fc.items if i.L == L and i.quantity == "R_o(L)"), fc


def test_a_job_that_cannot_measure_r_o_is_warned_with_the_fix(capsys, tmp_path):
    """paper-2d's L = 4096 high wing (40 full-curve samples from R = 0.35; the paper's R_o 0.36, this
    engine's 0.345 at L = 32 and 64): the forecast flags R_o there (no full-curve point below this
    engine's R_o), in --plan's text and --json, and its fix is computed: the job with the high wing
    started where the fix says forecasts R_o as measured, with an error below the target."""
    paper2d = REPO / "jobs" / "paper-2d.yaml"
    assert campaign_main([str(paper2d), "--plan", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    items = {(i["L"], i["quantity"]): i for i in obj["forecast"]["items"]}
    ro = items[(4096, "R_o(L)")]
    assert ro["status"] == "not measurable", ro
    assert any(w.startswith("R_o(L) at 2D L = 4096") for w in obj["forecast"]["warnings"])
    assert any(w.startswith("forecast: R_o(L) at 2D L = 4096") for w in obj["warnings"])
    assert all(items[(L, "R_o(L)")]["status"] == "ok" for L in (256, 512, 1024, 2048))
    m = re.search(r"full curves down to R = ([0-9.]+)", ro["fix"])
    assert m, ro["fix"]
    lo = float(m.group(1))
    assert lo < 0.345
    wing = "{dim: 2, L: 4096, R: {start: 0.35, stop: 0.45, step: 0.02}, samples: 40, stop: gamma_max}"
    text = paper2d.read_text()
    assert wing in text
    fixed = tmp_path / "paper-2d-fixed.yaml"
    fixed.write_text(text.replace(wing, wing.replace("start: 0.35", f"start: {lo}")))
    after, _ = _ro(fixed, 4096)
    assert after.status == "ok" and after.error <= TARGETS["R_o(L)"], after
    assert campaign_main([str(paper2d), "--plan"]) == 0
    out = capsys.readouterr().out
    assert "error forecast (packaged measurements" in out
    assert "warning: forecast: R_o(L) at 2D L = 4096" in out
