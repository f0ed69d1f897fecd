"""Result files through hpcepm-analyze: refusals (exit 2), partial and combined files, outputs and figures."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest
from synthetic import (
    Rows,
    Scaling,
    grid,
    job_hash,
    overshoot_curves,
    plain_curves,
    scaling_rows,
    write_results,
)

from hpcepm.analysis.reader import ResultFileError, read_results
from hpcepm.cli.analyze import main


def _small_rows(
    seed: int = 0, Ls=(8, 16), Rs=(0.4, 0.5, 0.6, 0.7), samples: int = 12
) -> tuple[Rows, np.ndarray]:
    return scaling_rows(Scaling(), 2, list(Ls), list(Rs), samples, np.random.default_rng(seed), K=10)


def _subset(rows: Rows, sel: np.ndarray) -> Rows:
    return Rows(**{k: (v[sel] if isinstance(v, np.ndarray) else v) for k, v in rows.__dict__.items()})


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def test_refuses_non_hpcepm_files(tmp_path, capsys):
    txt = tmp_path / "notes.h5"
    txt.write_text("not hdf5")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something-else"
    out = tmp_path / "rep"
    for p, words in (
        (txt, "not an HDF5 file"),
        (other, "not an hpcepm-results file"),
        (tmp_path / "missing.h5", "no such file"),
    ):
        assert main([str(p), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert words in err and str(p) in err
    assert not out.exists()


def test_refuses_newer_format_version(tmp_path, capsys):
    rows, g = _small_rows()
    p = tmp_path / "v2.h5"
    write_results(p, rows, g, format_version=2)
    assert main([str(p), "--out", str(tmp_path / "rep")]) == 2
    assert "format_version 2 is newer" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists()


def test_unwritable_out_exits_2_before_analysis(tmp_path, capsys):
    rows, g = _small_rows()
    p = tmp_path / "r.h5"
    write_results(p, rows, g)
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    assert main([str(p), "--out", str(blocker / "rep")]) == 2
    assert "cannot write there" in capsys.readouterr().err
    assert blocker.read_text() == "not a directory"


def test_refuses_mixed_jobs(tmp_path, capsys):
    rows, g = _small_rows()
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    write_results(a, rows, g, job_hash=job_hash("one"))
    write_results(b, rows, g, job_hash=job_hash("two"))
    assert main([str(a), str(b), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err
    assert "different jobs" in err and str(b) in err
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize(
    "args,key",
    [
        (["--bootstrap", "1"], "bootstrap"),
        (["--target-error", "0"], "target_error"),
        (["--seed", "-1"], "seed"),
        (["--plateau-fraction", "1"], "plateau_fraction"),
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, args, key):
    rows, g = _small_rows()
    p = tmp_path / "r.h5"
    write_results(p, rows, g)
    assert main([str(p), "--out", str(tmp_path / "rep"), *args]) == 2
    assert key in capsys.readouterr().err


def test_partial_file_counts_done_rows_only(tmp_path):
    rows, g = _small_rows(samples=10)
    rows.status[:] = 1
    # First point (L=8, R=0.4): 3 pending, 1 failed, 1 checkpointed; its done samples are 0..4.
    first = np.flatnonzero((rows.L == 8) & (rows.R == 0.4))
    rows.status[first[5:8]] = 0
    rows.status[first[8]] = 2
    rows.status[first[9]] = 3
    p = tmp_path / "partial.h5"
    write_results(p, rows, g)
    out = tmp_path / "rep"
    assert main([str(p), "--out", str(out), "--bootstrap", "50", "--no-figures"]) == 0
    s = json.loads((out / "summary.json").read_text())
    pt = s["points"][0]
    assert (
        pt["L"],
        pt["R"],
        pt["n_done"],
        pt["n_total"],
        pt["n_pending"],
        pt["n_failed"],
        pt["n_checkpointed"],
        pt["complete"],
    ) == (8, 0.4, 5, 10, 3, 1, 1, False)
    x = rows.dn_max[first[:5]]
    assert pt["dn_max_mean"] == pytest.approx(x.mean(), rel=1e-14)
    assert pt["chi_dn_max"] == pytest.approx(64 * np.var(x, ddof=1), rel=1e-12)
    assert s["incomplete_points"] == ["D=2 L=8 R=0.4: 5/10 done"]
    cv = s["curves"]["points"][0]
    assert (cv["L"], cv["R"], cv["n_done"]) == (8, 0.4, 5)
    assert np.allclose(cv["sigma_mean"], rows.sigma[first[:5]].mean(axis=0), rtol=1e-14, atol=0)
    assert np.allclose(cv["n_se"], rows.n[first[:5]].std(axis=0, ddof=1) / np.sqrt(5), rtol=1e-12, atol=0)
    assert all(q["complete"] for q in s["points"][1:])
    md = (out / "report.md").read_text()
    assert "Incomplete points" in md and "| 2 | 8 | 0.4 * | 5/10 |" in md


def test_files_of_one_job_combine_like_one_file(tmp_path):
    rows, g = _small_rows(samples=8)
    whole = tmp_path / "whole.h5"
    write_results(whole, rows, g)
    # Two shards: the second repeats half of the first's rows as pending and one as done (duplicate).
    T = rows.status.size
    a_sel = np.arange(T) < T // 2
    b = _subset(rows, np.arange(T) >= T // 2 - 4)
    b.status[:3] = 0
    write_results(tmp_path / "a.h5", _subset(rows, a_sel), g)
    write_results(tmp_path / "b.h5", b, g)
    opts = ["--bootstrap", "40", "--no-figures", "--seed", "3"]
    assert main([str(whole), "--out", str(tmp_path / "r1"), *opts]) == 0
    assert main([str(tmp_path / "a.h5"), str(tmp_path / "b.h5"), "--out", str(tmp_path / "r2"), *opts]) == 0
    s1 = json.loads((tmp_path / "r1/summary.json").read_text())
    s2 = json.loads((tmp_path / "r2/summary.json").read_text())
    assert s1["points"] == s2["points"] and s1["per_L"] == s2["per_L"]
    assert any("more than one file" in n for n in s2["notes"])
    c = read_results([tmp_path / "a.h5", tmp_path / "b.h5"])
    assert c.status.size == T and c.duplicates == 1


@pytest.mark.parametrize("rows_as_attr", [False, True])
def test_reader_reads_snapshots_of_done_rows(tmp_path, rows_as_attr):
    rows, g = _small_rows(samples=2)
    rows.status[0] = 0
    counts = np.arange(4 * 2 * 64).reshape(4, 2, 64)
    # the store (results/hdf5.py) fills unused entries with row -1: they must be skipped.
    snaps = {(2, 8): (np.array([0.5, 1.0]), np.array([0, 1, 2, -1]), counts)}
    write_results(tmp_path / "s.h5", rows, g, snapshots=snaps, rows_as_attr=rows_as_attr)
    c = read_results([tmp_path / "s.h5"])
    (s,) = c.snapshots
    assert (s.dim, s.L) == (2, 8) and list(s.rows) == [1, 2]
    assert s.counts.shape == (2, 2, 8, 8) and np.array_equal(s.counts[0].reshape(2, 64), counts[1])


def test_reader_rejects_broken_layout(tmp_path):
    rows, g = _small_rows()
    p = tmp_path / "broken.h5"
    write_results(p, rows, g)
    with h5py.File(p, "a") as f:
        del f["obs/dn_max"]
    with pytest.raises(ResultFileError, match="dataset missing"):
        read_results([p])


@pytest.fixture(scope="module")
def full_report(tmp_path_factory):
    """A 2-L campaign with a planted overshoot, snapshots and one incomplete point, analysed with figures."""
    d = tmp_path_factory.mktemp("full")
    Rs = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    rows, g = scaling_rows(Scaling(), 2, [8, 16], Rs, 30, np.random.default_rng(2), K=20)
    rows.sigma = overshoot_curves(rows.R, g, 0.45, np.random.default_rng(3))
    rows.status[-1] = 0
    counts = np.random.default_rng(4).integers(0, 5, size=(2, 1, 64))
    write_results(d / "r.h5", rows, g, snapshots={(2, 8): (np.array([1.0]), np.array([0, 1]), counts)})
    out = d / "report"
    assert main([str(d / "r.h5"), "--out", str(out), "--bootstrap", "60", "--seed", "1"]) == 0
    return d, out


def test_report_files_and_figures(full_report):
    _, out = full_report
    s = json.loads((out / "summary.json").read_text())
    expected = {
        "order_parameters_D2.png",
        "chi_dis_D2.png",
        "peak_fwhm_D2.png",
        "collapse_D2.png",
        "rc_ro_D2.png",
        "stress_strain_D2.png",
        "single_samples_D2.png",
        "snapshot_D2_L8.png",
        "error_time.png",
    }
    assert set(s["figures"]) == expected
    for name in expected:
        f = out / name
        assert png_size(f) == (800, 600) and f.stat().st_size > 5000  # README: PNG, 800 x 600 px
    md = (out / "report.md").read_text()
    for name in expected:
        assert f"]({name})" in md
    for part in (
        "## Points",
        "## Per L",
        "## Per L: R_c(L) three ways",
        "| argmax on the R grid | parabola vertex | collapse-adjusted |",
        "| FWHM in R | FWHM in r |",
        "R_o (from large R) | zero of O from small R |",
        "c (FWHM in r ~ N^-c) | nu = 1/(D c) | FWHM in R: c, nu |",
        "## Exponents across L",
        "## Error against run time",
        "Overshoot rule",
    ):
        assert part in md
    # one header line and one line per table row (the cell values: tests/test_analysis_values.py)
    for name, rows in (("summary_points.csv", s["points"]), ("summary_per_L.csv", s["per_L"]),
                       ("summary_cost_points.csv", s["cost"]["points"]),
                       ("summary_cost_per_L.csv", s["cost"]["per_L"])):
        assert len((out / name).read_text().splitlines()) == 1 + len(rows) > 1, name


def test_planted_overshoot_recovered(full_report):
    _, out = full_report
    s = json.loads((out / "summary.json").read_text())
    # Bump planted for R <= 0.45: the significance bracket is [0.4, 0.5] at both L, and the zero crossing
    # of O(R) comes right after 0.4 (O drops from the bump height at 0.4 to ~0 from 0.5 on, where noise
    # decides the sign: the bootstrap error says so).
    brackets = [(r["L"], r["x_o_signif"], r["x_o_signif_upper"]) for r in s["per_L"]]
    assert brackets == [(8, 0.4, 0.5), (16, 0.4, 0.5)]
    for r in s["per_L"]:
        assert 0.4 < r["x_o"] < 0.6 and r["x_o_err"] is not None and r["x_o_reason"] == ""
    assert [p["overshoots"] for p in s["points"] if p["L"] == 8] == [True, True, False, False, False, False]


def test_two_L_fits_done_and_rc_fit_refused(full_report):
    _, out = full_report
    e = json.loads((out / "summary.json").read_text())["exponents"]["D2"]["dn_max"]
    assert e["peak_fit"]["reason"] == "" and e["peak_fit"]["n_L"] == 2
    assert "need 3" in e["x_c_fit"]["reason"] and e["x_c_fit"]["x_c_inf"] is None


def test_analysis_is_deterministic(full_report, tmp_path):
    d, out = full_report
    assert main([str(d / "r.h5"), "--out", str(tmp_path), "--bootstrap", "60", "--seed", "1"]) == 0
    assert (tmp_path / "summary.json").read_bytes() == (out / "summary.json").read_bytes()
    assert (tmp_path / "chi_dis_D2.png").read_bytes() == (out / "chi_dis_D2.png").read_bytes()


def test_single_L_reports_missing_fits(tmp_path):
    rows, g = _small_rows(Ls=(8,), samples=10)
    write_results(tmp_path / "r.h5", rows, g)
    assert main([str(tmp_path / "r.h5"), "--out", str(tmp_path / "rep"), "--bootstrap", "20"]) == 0
    s = json.loads((tmp_path / "rep/summary.json").read_text())
    e = s["exponents"]["D2"]["dn_max"]
    assert "need 2" in e["peak_fit"]["reason"] and "need 2" in e["collapse"]["reason"]
    assert "collapse (D=2): not enough data" in s["figures_skipped"]


def test_random_thresholds_control_is_inverse_M(tmp_path):
    rows, g = _small_rows(samples=6)
    rows.M = 1.0 / rows.R  # the scaling rows' R values become x = 1/M
    rows.R = np.full(rows.R.size, 0.45)
    rows.sigma = plain_curves(rows.R.size, g, np.random.default_rng(0))
    write_results(tmp_path / "rt.h5", rows, g, variant="random_thresholds")
    assert (
        main([str(tmp_path / "rt.h5"), "--out", str(tmp_path / "rep"), "--bootstrap", "20", "--no-figures"])
        == 0
    )
    s = json.loads((tmp_path / "rep/summary.json").read_text())
    assert s["control_parameter"] == "1/M"
    assert [p["1/M"] for p in s["points"][:4]] == pytest.approx([0.4, 0.5, 0.6, 0.7])
    assert grid(10).size == len(g)


def test_partial_file_with_an_empty_L_and_uneven_points(tmp_path):
    """A running campaign: L=32 has no done row yet, the other points have different sample counts."""
    rows, g = _small_rows(Ls=(8, 16, 32), Rs=(0.3, 0.4, 0.5, 0.6, 0.7, 0.8), samples=12)
    rows.status[rows.L == 32] = 0
    rng = np.random.default_rng(9)
    rows.status[(rows.L != 32) & (rng.random(rows.L.size) < 0.3)] = 0
    write_results(tmp_path / "r.h5", rows, g)
    out = tmp_path / "rep"
    assert main([str(tmp_path / "r.h5"), "--out", str(out), "--bootstrap", "30"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert not any("Error" in t for t in s["figures_skipped"])
    assert "error_time.png" in s["figures"] and "chi_dis_D2.png" in s["figures"]
    per32 = [r for r in s["per_L"] if r["L"] == 32][0]
    assert per32["dn_max_x_c"] is None and "need 3" in per32["dn_max_reason"]
    assert len(s["incomplete_points"]) == sum(1 for p in s["points"] if not p["complete"]) >= 6
