"""The planner's price of the lazy engine path (plan/costmodel.py, "Engine path"): the measured ratio
r(D, L, stop) = t(lazy) / t(eager), applied where paths.chooses_lazy says a sample runs lazy, its
interpolation and extrapolation in N, the eager fallback without a table, result-file points of a lazy
L (no double application), and `python -m hpcepm.plan.calibrate --paths-only`."""

from __future__ import annotations

import copy
import json
import math

import h5py
import pytest

from hpcepm.analysis.reader import _job_precision
from hpcepm.job.jobfile import parse_job
from hpcepm.model import paths
from hpcepm.plan.calibrate import PACKAGED, extend, main
from hpcepm.plan.costmodel import PATH_SE_ONE, CostModel, path_ratio
from hpcepm.plan.counts import Point
from hpcepm.plan.machinefit import m_pred

# 2D L = 1024, 2048 and 3D L = 48, 64 (where the lazy path is the default), both rules in 2D
TABLE = {
    "2": {"dn_final": {"L": [1024, 2048], "factor": [0.6, 0.3], "rel_se": [0.05, 0.1]},
          "gamma_max": {"L": [1024, 2048], "factor": [0.8, 0.5], "rel_se": [0.04, 0.04]}},
    "3": {"dn_final": {"L": [48, 64], "factor": [0.5, 0.4], "rel_se": [0.1, 0.1]}},
}


def _model(table=TABLE) -> CostModel:
    m = CostModel.load(PACKAGED)
    m.paths = copy.deepcopy(table)
    return m


def _eager(m: CostModel) -> CostModel:
    e = copy.deepcopy(m)
    e.paths = {}
    return e


def test_path_ratio_power_law_in_N():
    """ln r linear in ln N between measured sizes; below the smallest the smallest's r; beyond the largest
    the power law of the last two, sigma = sqrt(se^2 + (k_r ln(N / N_top))^2) with k_r = max(sqrt(se_top^2
    + se_next^2), |ln r_top - ln r_top'|) / ln(N_top / N_next) (r_top' the two before it, extended)."""
    Ns, f, se = [1e6, 4e6], [0.8, 0.4], [0.05, 0.1]
    assert path_ratio(4e6, Ns, f, se) == pytest.approx((0.4, 0.1), rel=1e-12)
    r, s = path_ratio(2e6, Ns, f, se)  # halfway in ln N: the geometric mean, se linear in ln N
    assert r == pytest.approx(math.sqrt(0.32), rel=1e-12) and s == pytest.approx(0.075, rel=1e-12)
    assert path_ratio(1e5, Ns, f, se) == pytest.approx((0.8, 0.05), rel=1e-12)  # clamped below
    r, s = path_ratio(16e6, Ns, f, se)  # one more factor 4 in N: one more halving
    k = math.hypot(0.05, 0.1) / math.log(4.0)
    assert r == pytest.approx(0.2, rel=1e-12)
    assert s == pytest.approx(math.hypot(0.1, k * math.log(4.0)), rel=1e-12)
    # three sizes: the largest predicted from the two before it is off by ln 2 (0.8, 0.4 -> 0.2 expected,
    # 0.4 measured): that error per e-fold of N, beyond the largest
    r, s = path_ratio(64e6, [1e6, 4e6, 16e6], [0.8, 0.4, 0.4], [0.01, 0.01, 0.01])
    assert r == pytest.approx(0.4, rel=1e-12)
    assert s == pytest.approx(math.hypot(0.01, math.log(2.0)), rel=1e-12)
    assert path_ratio(9e6, [4e6], [0.5], [0.1]) == (0.5, 0.1)  # one size: its ratio everywhere


def test_ratio_applied_where_the_sample_runs_lazy_only():
    """The ratio multiplies the eager prediction exactly where paths.chooses_lazy is true (2D L >= 1024,
    3D L >= 48, float64), per stop rule, its relative error added in quadrature; nowhere else."""
    m = _model()
    e = _eager(m)
    for dim, L, stop, want, se in ((2, 1024, "dn_final", 0.6, 0.05), (2, 2048, "gamma_max", 0.5, 0.04),
                                   (3, 64, "dn_final", 0.4, 0.1)):
        assert paths.chooses_lazy(dim, L, "float64")
        a, b = m.predict(dim, L, 0.3, 2.0, stop=stop), e.predict(dim, L, 0.3, 2.0, stop=stop)
        assert a.seconds / b.seconds == pytest.approx(want, rel=1e-12)
        assert a.rel_sigma**2 - b.rel_sigma**2 == pytest.approx(se**2, rel=1e-9)
    for dim, L, prec in ((2, 512, "float64"), (3, 32, "float64"), (2, 2048, "float32"), (3, 64, "float32")):
        assert not paths.chooses_lazy(dim, L, prec)
        for stop in ("dn_final", "gamma_max"):
            a = m.predict(dim, L, 0.3, 2.0, stop=stop, precision=prec)
            b = e.predict(dim, L, 0.3, 2.0, stop=stop, precision=prec)
            assert (a.seconds, a.rel_sigma) == (b.seconds, b.rel_sigma)
            assert not any("lazy" in n for n in a.notes)
    # the packaged table prices the paper's largest lattices below their eager time, extrapolated
    pk, pe = CostModel.load(PACKAGED), _eager(CostModel.load(PACKAGED))
    for dim, L in ((2, 4096), (3, 164)):
        a, b = pk.predict(dim, L, 0.3, 2.0, stop="dn_final"), pe.predict(dim, L, 0.3, 2.0, stop="dn_final")
        assert 0.05 < a.seconds / b.seconds < 0.5 and a.rel_sigma > b.rel_sigma
        assert any("power law in N of the last two" in n for n in a.notes)


def test_no_paths_table_prices_the_eager_path_with_a_note(tmp_path):
    """An old calibration (no `paths` key) or a rule the table lacks: the eager time, and a note that the
    plan prints; a calibration without a table saves none."""
    d = _model().to_json()
    del d["paths"]
    old = CostModel.from_json(d)
    assert old.paths == {} and "paths" not in old.to_json()
    e = _eager(CostModel.load(PACKAGED))
    for m, dim, L, stop in ((old, 2, 2048, "dn_final"), (_model(), 3, 64, "gamma_max")):
        a, b = m.predict(dim, L, 0.3, 2.0, stop=stop), e.predict(dim, L, 0.3, 2.0, stop=stop)
        assert a.seconds == b.seconds
        assert any(f"no lazy / eager timing for D={dim}, stop {stop}" in n for n in a.notes), a.notes
    from hpcepm.plan.planner import plan_job

    job = parse_job("name: p\nseed: 1\nstop: dn_final\noutput: p.h5\n"
                    "ensembles:\n  - {dim: 2, L: [512, 1024], R: 0.3, samples: 2}\n", tmp_path)
    plan = plan_job(job, old, "test")
    assert any("runs the lazy engine path" in n for n in plan.notes)
    with_table = plan_job(job, _model(), "test")
    assert not any("runs the lazy engine path" in n for n in with_table.notes)
    r = {row.L: row.sec for row in with_table.rows}, {row.L: row.sec for row in plan.rows}
    assert r[0][512] == r[1][512] and r[0][1024] / r[1][1024] == pytest.approx(0.6, rel=1e-9)


def _pilot_points(m: CostModel, path: str, slow: float) -> list[Point]:
    """Result-file points at 2D L = 1024, 2048 (stop dn_final) whose times are `slow` x the eager machine
    model, times the lazy ratio: what a pilot on a machine `slow` times slower measures on the lazy path."""
    pts = []
    for L in (1024, 2048):
        for x in (0.25, 0.3):
            c = {k: v[0] for k, v in m.predict_counts("standard", 2, L, x, 2.0, "dn_final")[0].items()}
            t = slow * m_pred(m.machine["2/dn_final"], c, m.unit_times(2, L)[0]) * m.lazy_ratio(2, L,
                                                                                                "dn_final")[0]
            pts.append(Point("standard", 2, L, x, 2.0, 1, 4, c, t, 0.1 * t, "pilot.h5", "dn_final", path))
    return pts


def test_a_lazy_pilot_is_not_divided_by_the_ratio_twice():
    """A pilot's rows at a lazy-path L hold lazy times: the machine factor fitted to them compares them
    with the eager model times the ratio, so a machine 2x slower gives a factor 2 (and the plan 2 r x the
    eager time), not 2 r (which the plan would multiply by r again)."""
    m = _model()
    lazy = extend(m, _pilot_points(m, paths.LAZY, 2.0))
    assert lazy.meta["result_factor"]["2"]["factor"] == pytest.approx(2.0, rel=1e-6)
    # the same times read as eager ones: the ratio would enter the factor (and then the plan once more)
    eager = extend(m, _pilot_points(m, paths.EAGER, 2.0))
    assert eager.meta["result_factor"]["2"]["factor"] == pytest.approx(2.0 * math.sqrt(0.6 * 0.3), rel=1e-6)
    # the point's path survives the calibration's JSON (an eager point writes no key)
    p = _pilot_points(m, paths.LAZY, 1.0)[0]
    assert Point.from_json(p.to_json()).path == paths.LAZY and "path" not in Point.from_json(
        {**p.to_json(), "path": "eager"}).to_json()


def test_result_file_precision_read_from_its_job_yaml(tmp_path):
    """points_from_results gives a point its lattice's default path in the job's precision, which the
    reader takes from the file's job_yaml (float64 where absent)."""
    for attrs, want in (({"job_yaml": "name: a\nprecision: float32\n"}, "float32"),
                        ({"job_yaml": "name: a\n"}, "float64"), ({}, "float64")):
        with h5py.File(tmp_path / "a.h5", "w") as f:
            f.attrs.update(attrs)
        with h5py.File(tmp_path / "a.h5", "r") as f:
            assert _job_precision(f.attrs) == want
    assert paths.default_path(2, 1024, "float64") == paths.LAZY
    assert paths.default_path(2, 1024, "float32") == paths.EAGER


def test_paths_only_writes_only_that_table(tmp_path):
    """--paths-only at tiny sizes (the path forced in the measurement): the calibration keeps every other
    key and value, gains the `paths` table of both stop rules and meta.paths_measured."""
    out = tmp_path / "cal.json"
    out.write_text(PACKAGED.read_text())
    before = json.loads(out.read_text())
    assert main(["--paths-only", "--samples", "1", "--sizes", "2:48,3:16", "--out", str(out)]) == 0
    after = json.loads(out.read_text())
    assert set(after) == set(before)
    for k in before:
        if k not in ("paths", "meta"):
            assert after[k] == before[k], k
    assert {k: v for k, v in after["meta"].items() if k != "paths_measured"} == {
        k: v for k, v in before["meta"].items() if k != "paths_measured"}
    assert after["meta"]["paths_measured"]["samples"] == 1
    tab = after["paths"]
    assert set(tab) == {"2", "3"} and all(set(tab[d]) == {"dn_final", "gamma_max"} for d in tab)
    for d, L in (("2", 48), ("3", 16)):
        for rule in ("dn_final", "gamma_max"):
            row, was = tab[d][rule], before["paths"][d][rule]
            assert row["L"] == sorted({L, *was["L"]})  # merged into the packaged entries
            i = row["L"].index(L)
            assert row["rel_se"][i] == PATH_SE_ONE and 0.05 < row["factor"][i] < 50
            assert [f for k, f in zip(row["L"], row["factor"], strict=True) if k != L] == was["factor"]


def test_paths_only_rules_keeps_the_other_rules_rows(tmp_path):
    """--rules gamma_max measures that rule alone: the packaged dn_final rows stay as they were."""
    out = tmp_path / "cal.json"
    out.write_text(PACKAGED.read_text())
    before = json.loads(out.read_text())["paths"]
    assert main(["--paths-only", "--samples", "1", "--sizes", "3:16", "--rules", "gamma_max",
                 "--out", str(out)]) == 0
    after = json.loads(out.read_text())
    for d in before:
        assert after["paths"][d]["dn_final"] == before[d]["dn_final"]
    assert after["paths"]["3"]["gamma_max"]["L"] == sorted({16, *before["3"]["gamma_max"]["L"]})
    meta = after["meta"]["paths_measured"]
    assert meta["rules"] == ["gamma_max"] and meta["sizes"] == ["3:16"]
    # how the kept rows were measured stays in the file
    assert any("dn_final" in m["rules"] and m["sizes"] for m in meta["earlier"])
    assert main(["--paths-only", "--rules", "full", "--out", str(out)]) == 2


def test_paths_only_merges_per_size(tmp_path):
    """A size measured alone replaces its own entry and keeps the others of its rule: 3:16, then 3:24 and
    3:16 again, then 2:48; every earlier measurement that still holds an entry stays in meta."""
    out = tmp_path / "cal.json"
    out.write_text(PACKAGED.read_text())
    packaged = json.loads(out.read_text())["paths"]
    run = ["--paths-only", "--samples", "1", "--rules", "gamma_max", "--out", str(out), "--sizes"]
    assert main([*run, "3:16"]) == 0
    first = json.loads(out.read_text())["paths"]["3"]["gamma_max"]
    i16 = first["L"].index(16)
    assert main([*run, "3:24"]) == 0
    second = json.loads(out.read_text())
    row = second["paths"]["3"]["gamma_max"]
    assert row["L"] == sorted({16, 24, *packaged["3"]["gamma_max"]["L"]})
    assert row["factor"][row["L"].index(16)] == first["factor"][i16]  # kept, to the bit
    assert [m["sizes"] for m in second["meta"]["paths_measured"]["earlier"]][0] == ["3:16"]
    assert main([*run, "2:48"]) == 0
    third = json.loads(out.read_text())
    assert third["paths"]["3"]["gamma_max"] == row
    assert third["paths"]["2"]["dn_final"] == packaged["2"]["dn_final"]
    assert 48 in third["paths"]["2"]["gamma_max"]["L"]
    sizes = [m["sizes"] for m in third["meta"]["paths_measured"]["earlier"]]
    assert ["3:24"] in sizes and ["3:16"] in sizes  # both still hold an entry


@pytest.mark.parametrize("argv,msg", [
    (["--sizes", "2:100"], "not a multiple of the block side 16"),
    (["--sizes", "2-64"], "is not D:L"),
    (["--sizes", "4:16"], "the dimension must be 2 or 3"),
    (["--sizes", "2:48,2:48"], "given twice"),
    (["--samples", "0"], "at least one sample"),
    (["--block", "0"], "a positive block side"),
    (["--block", "8", "--sizes", "3:12"], "not a multiple of the block side 8"),
    (["--block", "2", "--sizes", "3:8"], "not a disorder"),
])
def test_paths_only_refuses_bad_input(argv, msg, tmp_path, capsys):
    out = tmp_path / "cal.json"
    out.write_text(PACKAGED.read_text())
    assert main(["--paths-only", "--out", str(out), *argv]) == 2
    assert msg in capsys.readouterr().err
    assert out.read_text() == PACKAGED.read_text()  # nothing written


def test_paths_only_refuses_a_missing_calibration_and_stray_flags(tmp_path, capsys):
    missing = tmp_path / "none.json"
    assert main(["--paths-only", "--sizes", "2:48", "--out", str(missing)]) == 2
    assert "unreadable calibration" in capsys.readouterr().err and not missing.exists()
    assert main(["--precision-only", "--sizes", "2:48", "--out", str(missing)]) == 2
    assert "go with --paths-only" in capsys.readouterr().err and not missing.exists()


def test_packaged_paths_table_says_how_it_was_measured_and_is_lazy_sized():
    """The packaged table says how it was measured (one machine, both stop rules, the seeds), and holds
    only sizes where the lazy path runs; every ratio is a gain (< 1) at those sizes."""
    m = CostModel.load(PACKAGED)
    meta = m.meta["paths_measured"]
    assert meta["samples"] >= 1 and "profile_run" in meta["seeds"] and meta["cpu"]
    measured = [meta, *meta.get("earlier", [])]
    assert {r for m in measured for r in m["rules"]} == {"dn_final", "gamma_max"}
    for d, rules in m.paths.items():
        assert set(rules) == {"dn_final", "gamma_max"}
        for row in rules.values():
            assert all(paths.chooses_lazy(int(d), L, "float64") for L in row["L"])
            assert len(row["L"]) == len(row["factor"]) == len(row["rel_se"])
            assert all(0 < f < 1 for f in row["factor"])
