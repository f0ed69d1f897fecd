"""What `--plan` says (issue 26, "What the plan and the progress line say"): one line per ensemble under each
(D, L) row, a pilot of another dimension that cannot calibrate the job, the pilot's fitted machine factor,
rows whose wall time is twice their CPU time, and which machine measured the packaged calibration. A real
small campaign (2D L = 16, 32; a stopped and a full-curve ensemble at each L) feeds the calibrations."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from hpcepm.cli.campaign import main as campaign_main
from hpcepm.job.jobfile import load_job
from hpcepm.plan.calibrate import PACKAGED, base_model, load_model, machines_of
from hpcepm.plan.costmodel import CostModel
from hpcepm.plan.planner import plan_job

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}

SAYS = """
name: says
seed: 21
gamma_max: 1.0
dgamma: 0.02
stop: dn_final
output: says.h5
ensembles:
  - {dim: 2, L: [16, 32], R: [0.2, 0.3], samples: 4}
  - {dim: 2, L: [16, 32], R: [0.5, 0.6], samples: 4, stop: gamma_max}
"""


@pytest.fixture(scope="module")
def says(tmp_path_factory):
    d = tmp_path_factory.mktemp("says")
    job = d / "says.yaml"
    job.write_text(SAYS)
    r = subprocess.run([sys.executable, "-m", "hpcepm.cli.campaign", str(job)], cwd=d, env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return job, d / "says.h5"


def _plan(capsys, *argv: str) -> tuple[dict, str]:
    assert campaign_main([*argv, "--plan", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert campaign_main([*argv, "--plan"]) == 0
    return obj, capsys.readouterr().out


def test_plan_has_one_line_per_ensemble(capsys):
    """paper-2d: each L's row sums its low wing, core (stopped) and high wing (full curves); each gets its
    own line with its own seconds per sample and stop rule, in text and --json."""
    job = str(REPO / "jobs" / "paper-2d.yaml")
    obj, text = _plan(capsys, job)
    lines = text.splitlines()
    for r in obj["rows"]:
        parts = r["ensembles"]
        assert [q["stop"] for q in parts] == ["dn_final", "dn_final", "gamma_max"], r["L"]
        assert sum(q["tasks"] for q in parts) == r["tasks"]
        assert math.isclose(sum(q["core_hours"] for q in parts), r["core_hours"], rel_tol=1e-9)
        assert math.isclose(sum(q["seconds_per_sample"] * q["tasks"] for q in parts),
                            r["seconds_per_sample"] * r["tasks"], rel_tol=1e-9)
        assert parts[2]["seconds_per_sample"] > 3 * parts[1]["seconds_per_sample"]  # full curves cost more
        assert max(q["seconds_per_sample_max"] for q in parts) == r["seconds_per_sample_max"]
        i = next(k for k, ln in enumerate(lines) if ln.split()[:2] == ["2", str(r["L"])])
        assert [ln.split()[-1] for ln in lines[i + 1:i + 4]] == ["dn_final", "dn_final", "gamma_max"]
        assert [int(ln.split()[3]) for ln in lines[i + 1:i + 4]] == [q["tasks"] for q in parts]
    one = load_job(REPO / "jobs" / "smoke.yaml")  # one ensemble per L: no part lines
    assert all(not r.parts for r in plan_job(one, *load_model([])).rows)


def test_calibrate_with_another_dimension_says_it_cannot(says, capsys):
    """A 2D pilot given to a 3D job: the plan says the file cannot calibrate that job, counts none of its
    task times, has no machine factor, and is the packaged calibration's plan."""
    _, h5 = says
    job = str(REPO / "jobs" / "paper-3d.yaml")
    obj, text = _plan(capsys, job, "--calibrate", str(h5))
    ref, _ = _plan(capsys, job)
    src = obj["model_source"]
    assert "cannot calibrate this job" in src and "D=2, the job is D=3" in src
    assert "task time(s) from" not in src
    assert obj["machine_factor"] == {} and "machine factor" not in text
    assert math.isclose(obj["totals"]["core_hours"], ref["totals"]["core_hours"], rel_tol=1e-12)


def test_the_pilots_machine_factor_is_printed(says, capsys):
    """The factor the pilot's task times put on the machine terms (machinefit.machine_factor) is printed
    and in --json: the fitted lam over the packaged lam, on the two largest L of the pilot."""
    job, h5 = says
    obj, text = _plan(capsys, str(job), "--calibrate", str(h5))
    mf = obj["machine_factor"]["2"]
    model, _ = load_model([str(h5)])
    base = CostModel.load(PACKAGED) if base_model()[1].startswith("packaged") else base_model()[0]
    assert math.isclose(mf["factor"], model.machine["2"].lam / base.machine["2"].lam, rel_tol=1e-9)
    assert mf["L"] == [16, 32] and mf["tasks"] == 32 and 0 <= mf["rms"] < 1
    assert f"machine factor D=2: x{mf['factor']:.3g}" in text
    assert "+ 32 task time(s) from" in obj["model_source"]


def test_wall_time_twice_the_cpu_time_is_flagged(says, tmp_path, capsys):
    """A pilot's (D, L) whose wall time is >= 2x its CPU time is named in the plan's warnings; the others
    are not, nor are tasks too short (< 1 s of CPU) for their wall time to say anything (the real file's
    ~10 ms tasks: wall up to 3.7x CPU, from the row writes)."""
    job, h5 = says
    slow = tmp_path / "slow.h5"
    shutil.copy(h5, slow)
    with h5py.File(slow, "r+") as f:
        L = f["tasks/L"][...]
        cpu = np.full(L.shape, 2.0)
        f["tasks/cpu_s"][...] = cpu
        f["tasks/wall_s"][...] = np.where(L == 32, 2.4 * cpu, 1.1 * cpu)
    obj, text = _plan(capsys, str(job), "--calibrate", str(slow))
    flagged = [w for w in obj["warnings"] if "wall time" in w]
    assert len(flagged) == 1, flagged
    assert "D=2 L=32: wall time 2.4x the CPU time over 16 task(s)" in flagged[0], flagged
    assert "warning: " + flagged[0] in text
    obj, _ = _plan(capsys, str(job), "--calibrate", str(h5))
    assert not [w for w in obj["warnings"] if "wall time" in w]


def test_the_header_names_the_calibrations_machines():
    """The cost-model line names the machine of each part of a calibration: the unit times' and machine
    terms' host, CPU and date, and those of the parts measured in other sessions (stop-rule factors,
    precision ratios, path ratios, count points: calibration.json's meta). The packaged calibration is one
    machine's: every such part says "the same machine"."""
    meta = json.loads(PACKAGED.read_text())["meta"]
    said = machines_of(meta)
    assert said.startswith(f"unit times, counts and machine terms on {meta['host']}, {meta['cpu']}, "
                           f"{meta['cores']} cores, {meta['date'][:10]}")
    parts = {"stops_measured": "stop-rule factors", "precision_measured": "precision ratios",
             "paths_measured": "lazy / eager path ratios",
             "counts_measured": "counts of large lattices (any machine's)"}
    assert {"paths_measured", "counts_measured"} <= set(meta)
    for key, what in parts.items():
        if key in meta:
            assert f"{what} on the same machine, {meta[key]['date'][:10]}" in said, (key, said)
    other = {"host": "h2", "cpu": "Other CPU", "cores": 4, "date": "2026-01-01T00:00:00Z"}
    for key, what in parts.items():
        assert f"{what} on h2, Other CPU, 4 cores, 2026-01-01" in machines_of(dict(meta, **{key: other}))
    if base_model()[1].startswith("packaged"):
        assert said in load_model([])[1]
