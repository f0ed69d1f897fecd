"""The counts fits piecewise in N and the count points of large lattices (hpcepm/plan/counts.py,
measure.count_points): their counts join the fits, their times no time fit."""

from __future__ import annotations

import math

import pytest

from hpcepm.model import stops
from hpcepm.plan.costmodel import build
from hpcepm.plan.counts import COUNTS, CountFit, CountFits, Point, fit_count
from hpcepm.plan.machinefit import COUNTS_ONLY, MachineFit, m_pred

LS = (32, 64, 128, 256, 512, 1024, 2048)


def _counts(N: float, x: float, bend: float = 0.0) -> dict[str, float]:
    """Planted power laws; `bend`: an extra slope of every count above N = 256^2 (a crossover)."""
    k = max(1.0, N / 256**2) ** bend
    return {"triggers": 3.0 * N**0.7 * (1 + x) * k, "sparse_steps": 2.0 * N**0.75 * k, "events": 2.3 * N * k,
            "fft_steps": 0.03 * N**1.02 * k, "sparse_events": 1.2 * N**0.95 * k}


def _points(Ls=LS, xs=(0.2, 0.4, 0.6), bend=0.0, source="engine", stop=stops.FULL_RUN, t=1.0):
    return [Point("standard", 2, L, x, 2.0, 1, 4, _counts(L**2, x, bend), t, 0.1 * t, source, stop)
            for L in Ls for x in xs]


def test_count_fit_is_piecewise_in_N():
    """A crossover at N = 256^2 (slope +0.5 above it): each L is predicted by the window around it, to 2 %,
    the small L as well as the large (a single fit of the three largest L misses L = 64 by 4x)."""
    pts = _points(bend=0.5)
    for c in COUNTS:
        fit = fit_count(pts, c)
        assert len(fit.pieces) == len(LS) - 2
        for L in (64, 128, 2048):
            want = _counts(L**2, 0.4, 0.5)[c]
            assert abs(fit.predict(L**2, 0.4)[0] / want - 1) < 0.02, (c, L)
    top = fit_count(pts, "events").pieces[-1]
    assert top.predict(64**2, 0.4)[0] / _counts(64**2, 0.4, 0.5)["events"] < 0.3


def test_count_fits_read_a_single_fit():
    """A calibration saved before the fits were piecewise holds one fit per count: read as one piece."""
    one = fit_count(_points(Ls=(64, 128, 256)), "events").pieces[-1]
    back = CountFits.from_json(one.to_json())
    assert len(back.pieces) == 1 and back.predict(512**2, 0.3) == one.predict(512**2, 0.3)
    assert isinstance(back.pieces[0], CountFit) and back.k_extrap == one.k_extrap


def _units():
    Ls = list(LS)
    a = [1e-9 * L**2 for L in Ls]
    return {"1": {"2": {"L": Ls, "trigger": a, "sparse1": a, "site": [0.4 * v for v in a],
                        "fft": [5 * v * math.log2(L**2) for v, L in zip(a, Ls, strict=True)]}}}


@pytest.mark.parametrize("stop", [stops.FULL_RUN, "dn_final"])
def test_count_points_enter_the_counts_not_the_time(stop):
    """Engine points at L <= 256 timed by a planted machine, plus count points at L = 512 ... 2048 whose
    counts bend (up for full runs, down for stopped ones: below the full runs' cap) and whose times are
    absurd (1e6 s): the counts at L = 2048 are the count points', the machine terms (the full runs' and
    the stop rule's) and the sample spread exactly those fitted without the count points."""
    units = _units()
    truth = MachineFit(lam=1.3, tau_T=1e-5)
    probe = build(_points(Ls=(64, 128, 256)), units, {"procs": 1}, {})
    eng = []
    for rule in (stops.FULL_RUN, "dn_final"):
        for p in _points(Ls=(64, 128, 256), stop=rule):
            p.t = m_pred(truth, p.counts, probe.unit_times(2, p.L)[0])
            p.t_sd = 0.05 * p.t
            eng.append(p)
    bend = 0.5 if stop == stops.FULL_RUN else -0.3
    big = [p for p in _points(bend=bend, source=COUNTS_ONLY, stop=stop, t=1e6) if p.L >= 512]
    without = build(eng, units, {"procs": 1}, {})
    with_ = build(eng + big, units, {"procs": 1}, {})
    assert with_.machine.keys() == without.machine.keys()
    for k in without.machine:
        assert with_.machine[k].to_json() == without.machine[k].to_json(), k
    assert with_.cv == without.cv
    got, _ = with_.predict_counts("standard", 2, 2048, 0.4, 2.0, stop)
    for c in COUNTS:
        assert abs(got[c][0] / _counts(2048**2, 0.4, bend)[c] - 1) < 0.02, c


def test_count_points_hold_the_engines_counts():
    """count_points at a tiny size: one point per strain of the full run (ceil(samples / 2) seeds), one per
    early rule at the largest strain (`samples` seeds), each the mean of profile_run's counters."""
    from hpcepm.plan.measure import PROFILE_GAMMAS, count_points, profile_run

    pts = count_points({(2, 32): (stops.NAMES, (0.3,))}, samples=2)
    full = [p for p in pts if p.stop == stops.FULL_RUN]
    stopped = [p for p in pts if p.stop == "dn_final"]
    assert [p.gamma for p in full] == sorted(PROFILE_GAMMAS) and len(stopped) == 1
    assert all(p.source == COUNTS_ONLY and p.path == "eager" and p.L == 32 for p in pts)
    assert all(p.n == 1 for p in full) and stopped[0].n == 2
    prof = profile_run(2, 32, 0.3, 0, PROFILE_GAMMAS)
    for p, r in zip(full, prof, strict=True):
        assert p.counts == {c: float(r[c]) for c in COUNTS}
    ends = [profile_run(2, 32, 0.3, s, (2.0,), stop="dn_final")[-1] for s in (0, 1)]
    assert stopped[0].counts == {c: (ends[0][c] + ends[1][c]) / 2 for c in COUNTS}


@pytest.mark.parametrize("argv,msg", [
    (["--sizes", "2:99"], "not one of the count sizes"),
    (["--sizes", "2-64"], "is not D:L"),
    (["--samples", "0"], "at least one sample"),
    (["--rules", "dn_final"], "go with --paths-only"),
    (["--x", "0.33"], "none of the x values of the sizes"),
    (["--sizes", "2:2048", "--x", "0.55"], "none of the x values of the sizes (0.2, 0.26"),
    (["--x", "0.2,a"], "numbers separated by commas"),
])
def test_counts_only_refuses_bad_input(argv, msg, tmp_path, capsys):
    from hpcepm.plan.calibrate import PACKAGED, main

    out = tmp_path / "cal.json"
    out.write_text(PACKAGED.read_text())
    assert main(["--counts-only", "--out", str(out), *argv]) == 2
    assert msg in capsys.readouterr().err
    assert out.read_text() == PACKAGED.read_text()  # nothing written


def test_counts_only_merges_per_point(tmp_path, capsys):
    """A measured (D, L, x, rule) replaces its own points only: x = 0.3 then 0.4 at a tiny size, both kept,
    and the packaged count points as they were; --x without --counts-only exits 2."""
    from hpcepm.plan.calibrate import PACKAGED, main
    from hpcepm.plan.costmodel import CostModel
    from hpcepm.plan.measure import remeasure_counts

    out = tmp_path / "cal.json"
    out.write_text(PACKAGED.read_text())
    packaged = [p.to_json() for p in CostModel.load(PACKAGED).points if p.source == COUNTS_ONLY]
    for x in (0.3, 0.4, 0.3):
        remeasure_counts(out, samples=1, runs={(2, 32): (("dn_final",), (x,))}, log=None)
    pts = CostModel.load(out).points
    mine = sorted(p.x for p in pts if p.source == COUNTS_ONLY and p.L == 32)
    assert mine == [0.3, 0.4]
    assert [p.to_json() for p in pts if p.source == COUNTS_ONLY and p.L != 32] == packaged
    assert main(["--precision-only", "--x", "0.3", "--out", str(out)]) == 2
    assert "--x goes with --counts-only" in capsys.readouterr().err
