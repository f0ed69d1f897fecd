"""--refine sized by the error forecast (hpcepm/plan/sizing.py): per-quantity targets, the paper's lower count
as a floor, full-curve windows that bracket R_o(L). Real small pilots (2D L = 32, 40 samples; 3D L = 8, 30
samples; full curves; ~10 s together), refined for jobs that add paper sizes (planned, never run)."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hpcepm.analysis import paper
from hpcepm.cli.campaign import main as campaign_main
from hpcepm.job.jobfile import load_job
from hpcepm.plan import forecast as fcast
from hpcepm.plan import sizing
from hpcepm.plan.calibrate import load_model
from hpcepm.plan.refine import refine, refined_job
from hpcepm.plan.sizing import DEFAULT_TARGETS, QUANTITIES, TargetError, parse_targets

ENV = {**os.environ, "OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}
HEAD = "name: pilot\nseed: {seed}\ngamma_max: 2.0\ndgamma: 0.02\noutput: {out}.h5\nensembles:\n"
PILOT2 = "  - {dim: 2, L: 32, R: {start: 0.1, stop: 0.6, step: 0.05}, samples: 40}\n"
PILOT3 = "  - {dim: 3, L: 8, R: {start: 0.1, stop: 0.65, step: 0.05}, samples: 30}\n"
# the pilot's own L plus a paper size (its lower count 1000 in 2D, 800 in 3D), stopped core, short high wing
BIG2 = PILOT2 + (
    "  - {dim: 2, L: 256, R: {start: 0.15, stop: 0.3, step: 0.05}, samples: 40, stop: dn_final}\n"
    "  - {dim: 2, L: 256, R: [0.35, 0.4], samples: 40, stop: gamma_max}\n")
BIG3 = PILOT3 + (
    "  - {dim: 3, L: 48, R: {start: 0.25, stop: 0.35, step: 0.01}, samples: 40, stop: dn_final}\n"
    "  - {dim: 3, L: 48, R: {start: 0.37, stop: 0.45, step: 0.02}, samples: 40, stop: gamma_max}\n")


def _write(d: Path, name: str, body: str, seed: int, out: str) -> Path:
    p = d / f"{name}.yaml"
    p.write_text(HEAD.format(seed=seed, out=out) + body)
    return p


@pytest.fixture(scope="module")
def pilots(tmp_path_factory):
    d = tmp_path_factory.mktemp("refine-forecast")
    for name, body, seed in (("p2", PILOT2, 2612), ("p3", PILOT3, 2613)):
        job = _write(d, name, body, seed, name)
        r = subprocess.run([sys.executable, "-m", "hpcepm.cli.campaign", str(job)], cwd=d, env=ENV,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
    big2 = _write(d, "big2", BIG2, 2612, "p2")
    big3 = _write(d, "big3", BIG3, 2613, "p3")
    return d, big2, big3


def _refine(job_path: Path, h5: Path, targets=None, budget=None):
    job = load_job(job_path)
    t = dict(DEFAULT_TARGETS) if targets is None else targets
    return job, refine(job, [str(h5)], load_model([])[0], budget_h=budget, targets=t)


def _final_forecast(job, r, d: Path, h5: Path):
    """The forecast of the job --refine writes, made afresh from the pilot (not from sizing's own state)."""
    new = refined_job(job, r, d / "check.yaml")
    _, table = fcast.measure([str(h5)])
    pap = paper.for_variant(job.variant)
    return new, fcast.forecast(new, "", table, pap.dims, fcast.packaged_exponents(fcast.load_table()[1]))


def test_target_error_forms():
    """A single number keeps its old meaning (the height's relative error, no forecast pass); q=E,... names
    quantities, the others keep the defaults (forecast.TARGETS); bad forms are refused."""
    assert parse_targets("0.1") == 0.1
    t = parse_targets("rc=0.005, ro=0.02")
    assert t == {**DEFAULT_TARGETS, "rc": 0.005, "ro": 0.02}
    assert DEFAULT_TARGETS == {"rc": 0.01, "height": 0.1, "fwhm": 0.3, "ro": 0.01}
    assert set(QUANTITIES.values()) <= set(fcast.TARGETS)
    for bad in ("0", "1.5", "x", "rc=0", "foo=0.1", "rc=abc"):
        with pytest.raises(TargetError):
            parse_targets(bad)


def test_refine_meets_each_target_per_the_forecast(pilots):
    """(a) Every quantity the job serves at every L reaches its target in the forecast of the written job."""
    d, big2, _ = pilots
    h5 = d / "p2.h5"
    targets = {"rc": 0.01, "height": 0.08, "fwhm": 0.2, "ro": 0.015}
    job, r = _refine(big2, h5, targets)
    new, fc = _final_forecast(job, r, d, h5)
    seen = set()
    for it in fc.items:
        q = next((k for k, v in QUANTITIES.items() if v == it.quantity), None)
        if q is None:
            continue
        assert it.status in ("ok", "above target"), (it.L, it.quantity, it.note)
        assert it.error <= targets[q] * (1 + 1e-9), (it.L, it.quantity, it.error, it.n)
        seen.add((it.L, q))
    assert seen == {(L, q) for L in (32, 256) for q in QUANTITIES}
    # the printout's numbers are the same forecast's
    for p in r.quantities:
        assert p.status == "ok" and p.error_after <= p.target * (1 + 1e-9), p
    assert any(p.why.startswith("target") for p in r.quantities)
    # counts only go up, and the written job holds every old task
    for k, n in job.members().items():
        assert r.members[k] >= n
    assert {t.key_str for t in job.tasks()} <= {t.key_str for t in new.tasks()}


def test_refine_keeps_the_paper_floor_unless_the_forecast_says_fewer_suffice(pilots, monkeypatch):
    """(b) 2D L = 256 (the paper's lower count 1000): loose targets the forecast says 40-odd samples meet ->
    below the floor, said so; R_o made unmeasurable (its window may not grow: the cap) -> every stopped
    point of the window gets the floor."""
    d, big2, _ = pilots
    h5 = d / "p2.h5"
    floor = paper.for_variant("standard").dims[2].lower_count(256)
    assert floor == 1000 and paper.for_variant("standard").dims[3].lower_count(48) == 800
    loose = {"rc": 0.5, "height": 0.9, "fwhm": 0.9, "ro": 0.5}
    job, r = _refine(big2, h5, loose)
    low = [n for (dd, L, v), n in r.members.items()
           if L == 256 and job.member_stop(dd, L, v) != "gamma_max"]
    assert min(low) < floor
    assert any("below the paper's lower count 1000: the forecast says" in n for n in r.notes)
    assert all(p.status in ("ok", "not served") and "floor" not in p.why for p in r.quantities if p.L == 256)
    monkeypatch.setattr(sizing, "MAX_VALUES_PER_L", 16)  # the window has 16: no room
    job, r = _refine(big2, h5, loose)
    ro = next(p for p in r.quantities if p.L == 256 and p.quantity == "R_o(L)")
    assert ro.status == "not measurable"
    base = r.base or job
    win = {p.value for p in r.points[(2, 256)]}
    stopped = [(v, n) for (dd, L, v), n in r.members.items()
               if L == 256 and v in win and base.member_stop(dd, L, v) != "gamma_max"]
    assert stopped and all(n >= floor for _, n in stopped), stopped
    assert any("raised to the paper's lower count 1000" in n for n in r.notes)


def _full(r, job, L):
    base = r.base or job
    return sorted(v for (d, LL, v) in r.members if LL == L and base.member_stop(d, LL, v) == "gamma_max")


def test_refine_brackets_r_o_with_a_margin(pilots, tmp_path, capsys):
    """(c) 2D L = 256's full curves start at R = 0.35 above a stopped core, the forecast's R_o is 0.336 (this
    engine's, L = 32) and 0.36 (the paper's): the written job's full curves cover both -+ the error -+ the
    margin, the new ones halfway between the stopped values; 3D L = 48's high wing ends at 0.45, R_o ~ 0.7:
    extended above it, full curves; with a cap too small, said with the count it would need."""
    d, big2, big3 = pilots
    p3 = d / "p3.yaml"
    for path, h5, dim, L, extended in ((big2, d / "p2.h5", 2, 256, True), (p3, d / "p3.h5", 3, 8, True),
                                       (big3, d / "p3.h5", 3, 48, False)):
        job, r = _refine(path, h5)
        _, table = fcast.measure([str(h5)])
        m = fcast.measured_at(table, dim, L, paper.for_variant("standard").dims[dim],
                              fcast.packaged_exponents(fcast.load_table()[1]), [])
        cands = [v for v, _ in m.x_o_cands] or [m.x_o]
        full = _full(r, job, L)
        w = next(w for w in r.windows if w.L == L)
        # R_o -+ its forecast error -+ the margin inside the full curves (error and margin as printed, .2g)
        msg = next(x for x in w.messages if x.startswith("R_o "))
        got = re.search(r"\+- ([\d.e-]+) \(forecast\) \+- margin ([\d.e-]+)", msg)
        err, margin = float(got[1]), float(got[2])
        assert err > 0 and margin > 0
        tol = 0.01 * (err + margin)
        assert min(full) <= min(cands) - err - margin + tol, (L, full, cands, msg)
        assert max(full) >= max(cands) + err + margin - tol, (L, full, cands, msg)
        if extended:  # the refine's own window did not reach: the R_o pass added full curves
            assert w.ro_new_x and any("extended by" in msg for msg in w.messages), (L, w.messages)
            assert set(w.ro_new_x) <= set(full)
        else:  # L = 48: the first scan's wide window ("not extrapolated") already brackets it
            assert any("bracketed by the full-curve window" in msg for msg in w.messages), w.messages
        ro = next(p for p in r.quantities if p.L == L and p.quantity == "R_o(L)")
        assert ro.status == "ok", ro
        new = refined_job(job, r, tmp_path / f"n{L}.yaml")
        assert sorted(v for (dd, LL, v) in new.members() if LL == L
                      and new.member_stop(dd, LL, v) == "gamma_max") == full
    # the 2D low side: the stopped core keeps its values, the full curves go between them
    job, r = _refine(big2, d / "p2.h5")
    base = r.base or job
    stopped = {v for (dd, L, v) in r.members if L == 256 and base.member_stop(dd, L, v) != "gamma_max"}
    assert not set(_full(r, job, 256)) & stopped
    # the cap: said with the count needed, nothing extended
    out = tmp_path / "capped.yaml"
    old = sizing.MAX_VALUES_PER_L
    try:
        sizing.MAX_VALUES_PER_L = 25  # L = 8's refined window holds 25: no room for R_o's values
        assert campaign_main([str(p3), "--refine", str(d / "p3.h5"), "--out", str(out), "--json"]) == 0
    finally:
        sizing.MAX_VALUES_PER_L = old
    obj = json.loads(capsys.readouterr().out)
    w8 = next(w for w in obj["windows"] if w["L"] == 8)
    msg = next(m for m in w8["messages"] if "cannot be bracketed" in m)
    need = re.search(r"cap of 25 R values per L: it would need (\d+) \((\d+) new", msg)
    assert need and int(need[1]) > 25 and int(need[2]) >= 1 and w8["ro_new_x"] == [], msg
    assert max(a["value"] for a in obj["added"] if a["L"] == 8) < float(re.search(r"\.\.([\d.]+):", msg)[1])
    assert obj["target_error"] == DEFAULT_TARGETS


def test_refine_printout_and_json_per_quantity(pilots, tmp_path, capsys):
    """Text and --json: per quantity the target, the forecast error now and with the new counts, the samples
    and why; the counts printed are the job's."""
    d, big2, _ = pilots
    out = tmp_path / "r.yaml"
    argv = [str(big2), "--refine", str(d / "p2.h5"), "--out", str(out), "--target-error", "rc=0.01,ro=0.02"]
    assert campaign_main(argv) == 0
    text = capsys.readouterr().out
    assert "samples sized by the error forecast" in text and "rc=0.01" in text and "ro=0.02" in text
    row = next(ln for ln in text.splitlines() if ln.split()[:4] == ["2", "256", "R_o(L)", "0.02"])
    assert len(row.split()) >= 8
    new, old = load_job(out), load_job(big2)
    added = new.n_tasks - old.n_tasks
    assert f"added: {added} tasks" in text
    out2 = tmp_path / "r2.yaml"
    assert campaign_main(argv[:4] + [str(out2), *argv[5:], "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["added_tasks"] == added == sum(a["n_added"] for a in obj["added"])
    for p in obj["quantities"]:
        assert {"target", "error_before", "error_after", "n_before", "n_after", "why"} <= set(p)
    assert campaign_main([str(big2), "--refine", str(d / "p2.h5"), "--out", str(tmp_path / "x.yaml"),
                          "--target-error", "rc=zero"]) == 2
    assert "rc='zero'" in capsys.readouterr().err and not (tmp_path / "x.yaml").exists()


def test_single_number_target_is_the_old_rule(pilots):
    """(d) --target-error E: the greedy height allocation alone, as before (tests/test_refine.py pins its
    results): no forecast pass, no R_o values, members as refine(target=E) without targets."""
    d, big2, _ = pilots
    job = load_job(big2)
    pm = load_model([])[0]
    a = refine(job, [str(d / "p2.h5")], pm, target=0.1)
    assert a.targets is None and a.quantities == [] and a.base is None
    assert all(not w.ro_new_x for w in a.windows)
    b = refine(job, [str(d / "p2.h5")], pm, target=0.1, targets={"height": 0.1})
    assert b.targets is not None
    assert math.isclose(a.target, b.target)


def test_forecast_sizing_stays_within_the_budget(pilots):
    """--budget: the forecast pass adds only what the budget left after the greedy allocation allows; a
    quantity it could not pay for says 'budget'."""
    d, big2, _ = pilots
    h5 = d / "p2.h5"
    _, free = _refine(big2, h5)
    budget = free.added_core_h / 3
    job, r = _refine(big2, h5, budget=budget)
    greedy = refine(job, [str(h5)], load_model([])[0], budget_h=budget, target=DEFAULT_TARGETS["height"])
    assert r.added_core_h <= max(budget, greedy.added_core_h) * (1 + 1e-9)
    assert r.added_core_h < free.added_core_h
    assert any(p.why == "budget" or "budget" in " ".join(w.messages) for p in r.quantities
               for w in r.windows)
