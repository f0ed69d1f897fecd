"""--refine (hpcepm/plan/refine.py): synthetic result files with a planted chi_dis peak, and a real small
run (2D L = 32, 64, coarse R 0.1 .. 0.7, one refine round, the refined job run into the same file)."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi_helpers import env as test_env
from synthetic import Scaling, scaling_rows, write_results

from hpcepm.cli.campaign import main as campaign_main
from hpcepm.job.jobfile import load_job
from hpcepm.plan.calibrate import load_model
from hpcepm.plan.refine import MIN_SAMPLES, WING_FRACTION, refine, rel_var
from hpcepm.plan.windows import WINDOW_FWHM, analyze_peaks, grid_values, nice_step

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}

JOB = """
name: syn
seed: 9
gamma_max: 1.0
dgamma: 0.1
output: syn.h5
ensembles:
  - dim: 2
    L: {Ls}
    R: {{start: 0.1, stop: 0.9, step: 0.1}}
    samples: {n}
"""


def _setup(tmp_path, model: Scaling, Ls=(16, 32), rows_Ls=None, n=400, seed=0):
    job_path = tmp_path / "syn.yaml"
    job_path.write_text(JOB.format(Ls=list(Ls), n=n))
    job = load_job(job_path)
    Rs = [round(0.1 * k, 10) for k in range(1, 10)]
    rows, gamma = scaling_rows(model, 2, rows_Ls or Ls, Rs, n, np.random.default_rng(seed))
    rows.extra = {}
    # realistic counters, so that the rows could calibrate the planner too
    write_results(tmp_path / "syn.h5", rows, gamma, job_hash=job.model_hash())
    return job, job_path


def test_nice_step_and_grid_rules():
    assert nice_step(0.042) == 0.05 and nice_step(0.05) == 0.05 and nice_step(0.0199) == 0.02
    assert nice_step(0.3) == 0.25 and nice_step(1.9) == 2.0 and nice_step(0.0135) == 0.01
    for h in np.geomspace(1e-3, 1.0, 50):
        assert 1 / 1.42 <= nice_step(h) / h <= 1.42  # "about FWHM / 6"
    v = grid_values(0.21, 0.39, 0.05, existing=[0.3])
    assert v == [0.25, 0.35]  # 0.3 exists; multiples of 0.05 only
    assert grid_values(-0.1, 0.1, 0.05, existing=[]) == [0.05, 0.1]  # R > 0


def _check_window(r, key, true_xc, true_fwhm):
    w = next(w for w in r.windows if (w.dim, w.L) == key)
    assert w.status == "bracketed"
    assert abs(w.x_c - true_xc) < 0.03 + 2 * w.x_c_err
    assert abs(w.fwhm / true_fwhm - 1) < 0.35
    assert w.step == nice_step(w.fwhm / 6)
    xs = sorted(p.x for p in r.points[key])
    for x in w.new_x:
        assert abs(x / w.step - round(x / w.step)) < 1e-6
    lo, hi = w.x_c - WINDOW_FWHM * w.fwhm, w.x_c + WINDOW_FWHM * w.fwhm
    inside = [x for x in xs if lo - w.step <= x <= hi + w.step]
    assert min(inside) <= lo + w.step and max(inside) >= hi - w.step
    assert max(np.diff([x for x in xs if lo <= x <= hi])) <= w.step + 1e-9  # finely resolved
    return w


def test_refine_brackets_a_planted_peak(tmp_path):
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model)
    plan_model, _ = load_model([])
    r = refine(job, [str(tmp_path / "syn.h5")], plan_model, target=0.1)
    for L in (16, 32):
        _check_window(r, (2, L), float(model.Rc(L**2)), float(model.fwhm(L**2)))
        pp = r.points[(2, L)]
        assert all(p.n_new >= p.n_old for p in pp)
        assert all(p.n_new >= MIN_SAMPLES for p in pp if p.n_old == 0)
        peak = [p for p in pp if p.peak]
        top = max(p.n_new for p in peak)
        assert len(peak) >= 3
        assert all(p.n_new >= math.ceil(WING_FRACTION * top) for p in pp)
        assert math.sqrt(rel_var(pp)) <= 0.1 + 1e-9  # the target is reached (no budget)
    # the job keeps every old task and adds only
    for k, n in job.members().items():
        assert r.members[k] >= n


def test_refine_samples_follow_the_neyman_rule(tmp_path):
    """Within the height window the added samples go where w_j shape_j sqrt(g_j / c_j) is largest: the
    point nearest x_c (largest weight) gets the most."""
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model)
    r = refine(job, [str(tmp_path / "syn.h5")], load_model([])[0], target=0.05)
    for pp in r.points.values():
        peak = [p for p in pp if p.peak]
        best = max(peak, key=lambda p: abs(p.weight) * p.shape * math.sqrt(p.g / p.cost_h))
        assert best.n_new == max(p.n_new for p in peak)


def test_refine_respects_the_budget(tmp_path):
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model)
    pm = load_model([])[0]
    free = refine(job, [str(tmp_path / "syn.h5")], pm, target=0.02)
    budget = free.added_core_h / 4
    r = refine(job, [str(tmp_path / "syn.h5")], pm, target=0.02, budget_h=budget)
    assert r.added_core_h <= budget * (1 + 1e-9) or any("budget" in n for n in r.notes)
    assert sum(r.added.values()) < sum(free.added.values())


def test_refine_extends_an_unbracketed_side(tmp_path):
    """chi_dis still rising at R = 0.9: the high side is extended first, and said so."""
    model = Scaling(a=0.5, c=0.25, Rc_inf=1.4, A=2.0, b=0.5)  # R_c(16^2) = 1.275: beyond the scan
    job, _ = _setup(tmp_path, model)
    r = refine(job, [str(tmp_path / "syn.h5")], load_model([])[0])
    for L in (16, 32):
        w = next(w for w in r.windows if w.L == L)
        assert "extended high" in w.status
        assert any("still rising at the largest R" in m for m in w.messages)
        assert max(w.new_x) >= 1.2 - 1e-9 and min(w.new_x) > 0.9
        assert all(p.n_new >= MIN_SAMPLES for p in r.points[(2, L)] if p.n_old == 0)


def test_refine_predicts_the_window_of_an_unscanned_L(tmp_path):
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model, Ls=(16, 32, 64), rows_Ls=(16, 32))
    r = refine(job, [str(tmp_path / "syn.h5")], load_model([])[0])
    w = next(w for w in r.windows if w.L == 64)
    assert w.status == "predicted"
    true_xc, true_fw = float(model.Rc(64**2)), float(model.fwhm(64**2))
    assert w.lo <= true_xc - true_fw and w.hi >= true_xc + true_fw
    assert w.step <= true_fw / 4
    assert any(p.peak for p in r.points[(2, 64)])


def test_refine_reads_an_all_eager_pilot_of_a_job_with_lazy_lattices(tmp_path):
    """A pilot whose lattices all run the eager path has no engine_path in its hash (convention "engine
    path", hpcepm.job.jobfile); a job that adds lazy lattices refines from it (the same dynamics), and the
    refined job keeps the lazy job's hash. A file of another seed is still refused."""
    from hpcepm.plan.refine import RefineError, refined_job

    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    pilot, _ = _setup(tmp_path, model)  # L = 16, 32: its file carries the all-eager hash
    big_path = tmp_path / "big.yaml"
    big_path.write_text(JOB.format(Ls=[16, 32, 1024], n=400))
    big = load_job(big_path)
    assert "engine_path" in big.model() and big.model_hash() != pilot.model_hash()
    r = refine(big, [str(tmp_path / "syn.h5")], load_model([])[0])
    assert next(w for w in r.windows if w.L == 1024).status == "predicted"
    assert refined_job(big, r, tmp_path / "refined.yaml").model_hash() == big.model_hash()
    other = tmp_path / "other.yaml"
    other.write_text(big_path.read_text().replace("seed: 9", "seed: 10"))
    with pytest.raises(RefineError, match="another job"):
        refine(load_job(other), [str(tmp_path / "syn.h5")], load_model([])[0])


def test_refine_cli_writes_a_job_that_extends_the_same_file(tmp_path, capsys):
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, job_path = _setup(tmp_path, model)
    out = tmp_path / "sub" / "refined.yaml"
    out.parent.mkdir()
    argv = [str(job_path), "--refine", str(tmp_path / "syn.h5"), "--out", str(out)]
    assert campaign_main(argv) == 0
    text = capsys.readouterr().out
    assert "bracketed" in text and "core-hours" in text and "wrote" in text
    new = load_job(out)
    assert new.model_hash() == job.model_hash() and Path(new.output) == Path(job.output)
    assert {t.key_str for t in job.tasks()} <= {t.key_str for t in new.tasks()}
    assert campaign_main(argv) == 2  # --out exists: refused, file untouched
    assert "exists" in capsys.readouterr().err
    for bad, msg in ((["--target-error", "0"], "--target-error"), (["--budget", "-1"], "--budget")):
        assert campaign_main([*argv[:-1], str(tmp_path / "x.yaml"), *bad]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.yaml").exists()
    other = tmp_path / "other.yaml"
    other.write_text(job_path.read_text().replace("seed: 9", "seed: 10"))
    assert (
        campaign_main([str(other), "--refine", str(tmp_path / "syn.h5"), "--out", str(tmp_path / "y.yaml")])
        == 2
    )
    assert "another job" in capsys.readouterr().err


REAL = """
name: real
seed: 11
gamma_max: 1.5
dgamma: 0.01
output: real.h5
ensembles:
  - dim: 2
    L: [32, 64]
    R: {start: 0.1, stop: 0.7, step: 0.1}
    samples: 48
"""


def _campaign(job: Path, cwd: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hpcepm.cli.campaign", str(job)],
        cwd=cwd,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]


def test_refine_real_small_run(tmp_path, capsys):
    """Coarse scan R = 0.1 .. 0.7 at 2D L = 32, 64; one refine round; after running the refined job the
    peak is bracketed at both L and the grid around it is finer than the coarse 0.1."""
    from hpcepm.analysis.reader import read_results
    from hpcepm.analysis.stats import point_table

    job = tmp_path / "real.yaml"
    job.write_text(REAL)
    _campaign(job, tmp_path)
    out = tmp_path / "real-refined.yaml"
    assert (
        campaign_main(
            [str(job), "--refine", str(tmp_path / "real.h5"), "--out", str(out), "--target-error", "0.2"]
        )
        == 0
    )
    printed = capsys.readouterr().out
    _campaign(out, tmp_path)
    pts = point_table(read_results([str(tmp_path / "real.h5")]), bootstrap=200)
    peaks = analyze_peaks(pts)
    new = load_job(out)
    for L in (32, 64):
        x, chi, _, ps = peaks[(2, L)]
        assert math.isfinite(ps.peak.x_c), (L, ps.peak.reason, printed)
        near = x[np.abs(x - ps.peak.x_c) <= ps.peak.fwhm]
        assert near.size >= 4 and np.max(np.diff(near)) < 0.1 - 1e-9, (L, x)
        assert x.size > 7
    assert new.n_tasks > load_job(job).n_tasks


@pytest.mark.parametrize("bad", ["--budget", "--target-error"])
def test_refine_flags_need_refine(bad, capsys):
    assert campaign_main([str(REPO / "jobs" / "smoke.yaml"), "--plan", bad, "1"]) == 2
    assert "belongs to --refine" in capsys.readouterr().err


RT32 = """
name: rt32
variant: random_thresholds
seed: 12
gamma_max: 1.0
dgamma: 0.02
precision: float32
output: rt32.h5
ensembles:
  - {dim: 2, L: [16, 32], R: 0.3, M: {start: 0.8, stop: 1.6, step: 0.1}, samples: 8}
  - {dim: 2, L: [16, 32], R: 0.5, M: {start: 1.7, stop: 2.0, step: 0.1}, samples: 8}
"""


def test_refine_keeps_precision_and_each_ensembles_fixed_R(tmp_path, capsys):
    """--refine of a float32 random-thresholds job whose two ensembles fix two R values: the refined job is
    the same model (float32 kept), keeps every original task with its own R (the writer once gave every
    member the first ensemble's R and refused its own output as 'lost tasks'), and a value it adds next to
    an ensemble takes that ensemble's R."""
    job = tmp_path / "rt32.yaml"
    job.write_text(RT32)
    _campaign(job, tmp_path)
    out = tmp_path / "rt32-refined.yaml"
    assert campaign_main([str(job), "--refine", str(tmp_path / "rt32.h5"), "--out", str(out)]) == 0, (
        capsys.readouterr().err)
    old, new = load_job(job), load_job(out)
    assert new.precision == "float32" and new.model_hash() == old.model_hash()
    assert {t.key_str for t in old.tasks()} <= {t.key_str for t in new.tasks()}
    for t in new.tasks():
        assert t.params.R == (0.3 if t.params.M < 1.65 else 0.5), t.key_str


# ---------------------------------------------------------------- the runaway pilot of issue 26, as a fixture

# A shrunk jobs/paper-2d-pilot.yaml (L = 64 / 128 / 256 / 512 with 60 / 30 / 12 / 2 samples, the pilot's R
# values), chi_dis planted with R_c(L) = 0.229 / 0.222 / 0.200 and no peak inside L = 512's scan: R_c falls
# with L, so the fit R_c(N) = R_inf - A N^-b over the three bracketed L has no degree of freedom and b at
# its bound (the issue measured R_inf = -0.74 +- 157; the former rule widened the windows at L = 1024 ...
# 4096 to R = -60 ... +60 at steps of 0.0005-0.001, ~10^5 values per L, and ran for 14 min into 6.5 GB).
PILOT = ((64, [round(0.06 + 0.04 * k, 10) for k in range(11)], 60, 0.229),
         (128, [round(0.06 + 0.04 * k, 10) for k in range(11)], 30, 0.222),
         (256, [0.09, 0.13, 0.17, 0.2, 0.22, 0.24, 0.26, 0.3, 0.34, 0.38, 0.42], 12, 0.200),
         (512, [0.11, 0.15, 0.19, 0.22, 0.24, 0.26, 0.28, 0.32, 0.36, 0.4, 0.44], 2, 0.6))


@pytest.fixture(scope="module")
def runaway_pilot(tmp_path_factory):
    from synthetic import Rows

    d = tmp_path_factory.mktemp("runaway")
    job_path = d / "paper-2d.yaml"
    job_path.write_text((REPO / "jobs" / "paper-2d.yaml").read_text())
    rng = np.random.default_rng(0)
    parts = []
    for L, Rs, n, rc in PILOT:
        part, gamma = scaling_rows(Scaling(a=0.5, c=0.25, Rc_inf=rc, A=0.0), 2, [L], Rs, n, rng)
        parts.append(part)
    names = ("dim", "L", "R", "M", "sample", "status", "cpu_s", "dn_max", "dsig_max", "sigma", "n")
    rows = Rows(*(np.concatenate([getattr(p, f) for p in parts]) for f in names))
    write_results(d / "pilot.h5", rows, gamma, job_hash=load_job(job_path).model_hash())
    return job_path, d / "pilot.h5"


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_runaway_pilot_fixture_is_the_issues(runaway_pilot):
    """The fixture has what made --refine run away: three bracketed L whose x_c falls with L, a fit of
    x_c(N) that does not constrain it, and L = 512 not bracketed."""
    from hpcepm.analysis.reader import read_results
    from hpcepm.analysis.scaling import rc_fit
    from hpcepm.analysis.stats import point_table
    from hpcepm.plan.windows import _rc_unconstrained, _scan_window

    _, h5 = runaway_pilot
    peaks = analyze_peaks(point_table(read_results([str(h5)]), bootstrap=200, seed=0))
    w = {L: _scan_window(2, L, x, chi, ps) for (_, L), (x, chi, _, ps) in peaks.items()}
    assert [w[L].status for L in (64, 128, 256)] == ["bracketed"] * 3 and w[512].status == "extended high"
    xc = [w[L].x_c for L in (64, 128, 256)]
    assert xc[0] > xc[1] > xc[2] and abs(xc[0] - 0.229) < 0.01 and abs(xc[2] - 0.200) < 0.01, xc
    dxc = np.array([w[L].x_c_err for L in (64, 128, 256)])
    f = rc_fit(np.array([64.0, 128, 256]) ** 2, np.array(xc), dxc)
    assert f.dof == 0 and f.errors["x_inf"] > 1 and _rc_unconstrained(f, 0.0, math.inf)


def _refine_subprocess(job: Path, h5: Path, out: Path, *extra: str, target: str | None = "0.1"
                       ) -> subprocess.Popen:
    """The issue's command (--target-error 0.1 --budget 200000); target=None: the per-quantity defaults.
    The child starts with SIGINT at its default action, as under an interactive shell: a suite run in the
    background (nohup, `cmd &` in a script) inherits SIGINT ignored, and Python then installs no
    KeyboardInterrupt handler, so a Ctrl-C test would see the command finish (measured: exit 0)."""
    import signal

    tflag = ["--target-error", target] if target is not None else []
    return subprocess.Popen(
        [sys.executable, "-m", "hpcepm.cli.campaign", str(job), "--refine", str(h5), "--out", str(out),
         *tflag, "--budget", "200000", *extra],
        cwd=job.parent, env=test_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # this checkout first on PYTHONPATH: scripts/mutants.py's copy runs its own hpcepm


def _wait(p: subprocess.Popen, timeout: float = 120.0) -> tuple[int, float, str, str]:
    """(exit code, peak resident MiB of that process alone (os.wait4), stdout, stderr)."""
    import threading

    res = {}
    th = threading.Thread(target=lambda: res.update(out=p.stdout.read(), err=p.stderr.read()), daemon=True)
    th.start()
    timer = threading.Timer(timeout, p.kill)
    timer.start()
    try:
        _, status, usage = os.wait4(p.pid, 0)
    finally:
        timer.cancel()
    p.returncode = os.waitstatus_to_exitcode(status)
    th.join(10)
    return p.returncode, usage.ru_maxrss / 1024, res.get("out", ""), res.get("err", "")


@pytest.mark.parametrize("target", ["0.1", None], ids=["height-only", "per-quantity"])
def test_refine_of_the_runaway_pilot_is_quick_bounded_and_sane(runaway_pilot, target):
    """--refine of the runaway pilot: done in seconds (the issue's run: 14 min, 6.5 GB, nothing written),
    its peak memory bounded, every window inside R > 0 and at most MAX_VALUES_PER_L values wide; the L not
    scanned (1024 ... 4096) are not extrapolated from the unconstrained fit but get L = 256's window widened,
    and say why; the counts printed are those of the plan of the added tasks."""
    import json
    import re
    import time

    from hpcepm.plan.windows import MAX_VALUES_PER_L, NOT_EXTRAPOLATED, grid_count

    job, h5 = runaway_pilot
    out = job.parent / f"refined-{target}.yaml"
    t0 = time.monotonic()
    rc, rss_mib, text, err = _wait(_refine_subprocess(job, h5, out, target=target))
    wall = time.monotonic() - t0
    assert rc == 0, err[-3000:]
    assert wall < 60 and rss_mib < 1024, (wall, rss_mib)  # measured 3.3 s, 310 MiB on the 2-core machine
    new = load_job(out)
    assert all(v > 0 for _, _, v in new.members())
    # the same refinement as JSON, for its windows
    out2 = job.parent / f"refined-json-{target}.yaml"
    rc, _, js, err = _wait(_refine_subprocess(job, h5, out2, "--json", target=target))
    assert rc == 0, err[-3000:]
    windows = {w["L"]: w for w in json.loads(js)["windows"]}
    assert sorted(windows) == [256, 512, 1024, 2048, 4096]
    x256 = windows[256]["x_c"]
    for L, w in windows.items():
        assert 0 < w["lo"] < w["hi"] and grid_count(w["lo"], w["hi"], w["step"]) <= MAX_VALUES_PER_L, (L, w)
    for L in (1024, 2048, 4096):
        w = windows[L]
        assert w["status"] == NOT_EXTRAPOLATED, w
        assert w["lo"] < x256 < w["hi"] and w["hi"] - w["lo"] < 0.5, w
        assert any("through every point" in m for m in w["messages"]), w["messages"]
    # printed counts: per L, the values that get tasks and the tasks added are the plan's row
    blocks = re.findall(
        r"^D=2 L=(\d+): .*\n  window .*?: (\d+) R value\(s\) get tasks.*?; (\d+) task\(s\) added", text, re.M)
    plan_rows = re.findall(r"^ 2\s+(\d+)\s+(\d+) in \S+\s+(\d+)  ", text, re.M)
    assert len(blocks) == 5 and sorted(blocks) == sorted(plan_rows), (blocks, plan_rows, text)
    # ... and those of the job written: per L the values whose count grew and the tasks added, in total too
    old_m, new_m = load_job(job).members(), new.members()
    for L, n_values, n_tasks in blocks:
        grew = [k for k, n in new_m.items() if k[1] == int(L) and n > old_m.get(k, 0)]
        assert len(grew) == int(n_values), (L, grew)
        assert sum(new_m[k] - old_m.get(k, 0) for k in grew) == int(n_tasks), L
    added = int(re.search(r"^added: (\d+) tasks", text, re.M).group(1))
    assert new.n_tasks - load_job(job).n_tasks == added == sum(int(b[2]) for b in blocks)
    assert any("existing with more samples" in ln and ": 0 new" not in ln for ln in text.splitlines())


def test_refine_sigint_is_exit_130_nothing_written(runaway_pilot):
    """Ctrl-C while --refine computes: exit 130, one line on stderr, no traceback, no job and no
    temporary written."""
    import signal

    job, h5 = runaway_pilot
    out = job.parent / "interrupted.yaml"
    before = _listing(job.parent)
    p = _refine_subprocess(job, h5, out)
    first = p.stderr.readline()  # the command is past its imports and reading the results
    assert first.startswith("[refine] reading"), first
    p.send_signal(signal.SIGINT)
    rc, _, text, err = _wait(p)
    assert rc == 130, (rc, err)
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "hpcepm-campaign: interrupted, nothing written", err
    assert not out.exists() and _listing(job.parent) == before


def test_refine_refuses_when_every_window_is_over_the_cap(runaway_pilot, capsys, monkeypatch):
    """Every L's window holding more values than the cap per L (cap 8: the pilot's windows hold 17, 9, 29,
    29, 29): no L can be refined, so exit 2, one line naming each L, its window and count, the cap and the
    fix, nothing written (the values are counted before any is listed)."""
    import hpcepm.plan.refine as refine_mod

    job, h5 = runaway_pilot
    monkeypatch.setattr(refine_mod, "MAX_VALUES_PER_L", 8)
    out = job.parent / "capped.yaml"
    before = _listing(job.parent)
    assert campaign_main([str(job), "--refine", str(h5), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]
    assert line.startswith("hpcepm-campaign: error: no L can be refined, nothing written: D=2 L=256: "), err
    for L, n in ((256, 17), (512, 9), (1024, 29), (2048, 29), (4096, 29)):
        assert re.search(rf"D=2 L={L}: the [a-z ]+ window [0-9.]+\.\.[0-9.]+ at step [0-9.]+ holds {n} R "
                         r"values, more than the cap of 8 per L", line), (L, line)
    assert "add samples at this L" in line and "scan this L coarsely first" in line, line
    assert "Traceback" not in err and _listing(job.parent) == before


@pytest.mark.parametrize("target", ["0.1", None], ids=["height-only", "per-quantity"])
def test_refine_refines_every_L_within_the_cap(runaway_pilot, capsys, monkeypatch, target):
    """One L over the cap no longer stops the others: with a cap of 20, L = 1024 / 2048 / 4096 (29 values
    each in the window predicted from L = 256) are not refined, their members are the job's own, and each
    gets one line (printout and stderr) naming the L, its window, the count, the cap and the fix, and an
    entry in --json's `capped`; L = 256 and 512 (17 and 9 values) are refined, to the same members as
    without the cap (height-only: the allocation is per L without --budget); exit 0, the job written
    whole (no temporary left beside it)."""
    import json

    import hpcepm.plan.refine as refine_mod

    job, h5 = runaway_pilot
    tflag = ["--target-error", target] if target else []
    free = job.parent / f"uncapped-{target}.yaml"
    assert campaign_main([str(job), "--refine", str(h5), "--out", str(free), *tflag]) == 0
    capsys.readouterr()
    monkeypatch.setattr(refine_mod, "MAX_VALUES_PER_L", 20)
    out = job.parent / f"partly-capped-{target}.yaml"
    before = _listing(job.parent)
    assert campaign_main([str(job), "--refine", str(h5), "--out", str(out), *tflag]) == 0
    cap = capsys.readouterr()
    assert _listing(job.parent) == sorted(before + [out.name])
    old, new, unc = load_job(job).members(), load_job(out).members(), load_job(free).members()
    assert new != old
    for L in (1024, 2048, 4096):
        assert {k: n for k, n in new.items() if k[1] == L} == {k: n for k, n in old.items() if k[1] == L}
        want = (rf"^D=2 L={L}: the not extrapolated window [0-9.]+\.\.[0-9.]+ at step 0\.005 holds 29 R "
                r"values, more than the cap of 20 per L: not refined, its tasks kept as they are; "
                r"scan this L coarsely first")
        assert len(re.findall(want, cap.out, re.M)) == 1, cap.out
        assert len(re.findall(want.replace("^", "^hpcepm-campaign: warning: "), cap.err, re.M)) == 1, cap.err
        assert f"# D=2 L={L}: not refined" in out.read_text()
    for L in (256, 512):
        assert any(n > old.get(k, 0) for k, n in new.items() if k[1] == L), L
        if target:
            assert {k: n for k, n in new.items() if k[1] == L} == {k: n for k, n in unc.items() if k[1] == L}
    assert f"wrote {out}" in cap.out
    out2 = job.parent / f"partly-capped-{target}.json.yaml"
    assert campaign_main([str(job), "--refine", str(h5), "--out", str(out2), "--json", *tflag]) == 0
    js = json.loads(capsys.readouterr().out)
    assert [(c["L"], c["count"], c["cap"]) for c in js["capped"]] == [(1024, 29, 20), (2048, 29, 20),
                                                                         (4096, 29, 20)]
    assert sorted(w["L"] for w in js["windows"]) == [256, 512]
    assert load_job(out2).members() == new


def test_variant_axis_range_is_what_sample_params_accept():
    """Variant.axis_range (the windows' clamp) is the image of control_range under axis_of, and
    SampleParams refuses a control value at the range's edge and takes one just inside."""
    from hpcepm.model import variants
    from hpcepm.model.sample import SampleParams

    for v in variants.DECLARED:
        lo, hi = v.control_range
        a, b = v.axis_range
        assert a < b
        inside = lo + 0.5 if math.isinf(hi) else 0.5 * (lo + hi)
        assert a < v.axis_of(inside) < b
        kw = {"R": inside} if not v.uses_M else {"R": v.fixed_R, "M": inside}
        SampleParams(dim=2, L=8, variant=v.name, **kw)
        bad = {"R": lo} if not v.uses_M else {"R": v.fixed_R, "M": lo}
        with pytest.raises(ValueError):
            SampleParams(dim=2, L=8, variant=v.name, **bad)
        assert (a, b) == (0.0, math.inf)  # R > 0, M > 0 (1/M > 0)
    # the mapping, on ranges no variant declares yet: x = 1/M inverts and swaps the edges
    m = next(v for v in variants.DECLARED if v.uses_M)
    r = next(v for v in variants.DECLARED if not v.uses_M)
    assert dataclasses.replace(m, control_range=(0.5, 2.0)).axis_range == (0.5, 2.0)
    assert dataclasses.replace(m, control_range=(0.25, math.inf)).axis_range == (0.0, 4.0)
    assert dataclasses.replace(m, control_range=(0.0, 4.0)).axis_range == (0.25, math.inf)
    assert dataclasses.replace(r, control_range=(0.25, 2.0)).axis_range == (0.25, 2.0)


def test_rc_band_is_the_spread_of_refits():
    """sigma(x_c(N)) of a prediction (windows._rc_band, the delta method with the fit's covariance) is the
    spread of the predictions of refits to x_c(L) redrawn within their errors: the exact paper law
    x_c = 0.35 - 0.61 N^-0.14 at 2D L = 64 ... 1024 (and ... 512), err 0.004, predicted at L = 4096
    (measured: 0.0108 / 0.0235 against 0.0102 / 0.0209 from 300 refits; the parameters' errors
    propagated independently, the former rule, gave 0.085 / 0.15)."""
    from hpcepm.analysis.scaling import rc_fit
    from hpcepm.plan.windows import _rc_band

    N = 4096.0**2
    for Ls in ([64, 128, 256, 512, 1024], [64, 128, 256, 512]):
        Ns = np.array(Ls, float) ** 2
        xc, dxc = 0.35 - 0.61 * Ns**-0.14, np.full(len(Ls), 0.004)
        x, sig = _rc_band(rc_fit(Ns, xc, dxc), Ns, dxc, N)
        assert abs(x - (0.35 - 0.61 * N**-0.14)) < 1e-6
        rng = np.random.default_rng(0)
        preds = []
        for _ in range(300):
            g = rc_fit(Ns, xc + dxc * rng.standard_normal(len(Ls)), dxc)
            if g.ok:
                preds.append(g.params["x_inf"] - g.params["A"] * N ** -g.params["b"])
        assert len(preds) > 250
        assert 0.8 < sig / float(np.std(preds)) < 1.3, (Ls, sig, np.std(preds))


def test_refine_extrapolates_a_fit_that_constrains_x_c(tmp_path):
    """Four bracketed L of a planted law: the fit constrains x_c(N), the L not scanned is 'predicted' from
    it (not the fallback), and its window holds the true R_c within 3 sigma."""
    model = Scaling(a=0.5, c=0.25, Rc_inf=0.6, A=2.0, b=0.5)
    job, _ = _setup(tmp_path, model, Ls=(12, 16, 24, 32, 64), rows_Ls=(12, 16, 24, 32))
    r = refine(job, [str(tmp_path / "syn.h5")], load_model([])[0])
    w = next(w for w in r.windows if w.L == 64)
    assert w.status == "predicted" and any("(4 L, chi2/dof" in m for m in w.messages), w.messages
    true = float(model.Rc(64**2))
    assert abs(w.x_c - true) < 3 * w.x_c_err and w.lo < true < w.hi, (w.x_c, w.x_c_err, true)
