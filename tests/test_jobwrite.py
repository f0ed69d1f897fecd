"""A job writes its own YAML (hpcepm/job/writer.py): Job.members, Job.member_ensemble, Job.with_members,
Job.to_yaml; each convention of the writer's docstring pinned by the test of its name."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from hpcepm.job import JobError, load_job

STANDARD = """
name: w
seed: 5
gamma_max: 2.0
dgamma: 0.05
threads: 2
snapshots: [0.5, 1.0]
avalanches: true
max_avalanche_steps: 5000
stop: dn_final
output: out/w.h5
ensembles:
  - dim: 2
    L: [16, 24]
    R: {start: 0.1, stop: 0.3, step: 0.1}
    samples: {16: 4, 24: 3}
  - {dim: 2, L: 16, R: [0.6, 0.00001, 0.123456789012], samples: 2, stop: gamma_max}
"""

RT = """
name: rt
variant: random_thresholds
seed: 7
gamma_max: 2.0
dgamma: 0.05
precision: float32
output: rt.h5
ensembles:
  - {dim: 2, L: [8, 16], R: 0.3, M: {start: 0.8, stop: 1.0, step: 0.1}, samples: 3}
  - {dim: 2, L: 16, R: 0.5, M: [1.7, 1.9, 1.87654321], samples: 2, stop: dn_final}
"""


def _job(tmp_path: Path, text: str, name: str = "job.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return load_job(p)


def _same(a, b) -> bool:
    """Equal jobs (every compared field: text and source included) with the same tasks, keys and seeds."""
    return (a == b and a.model_hash() == b.model_hash()
            and [(t.key_str, t.seed_key, t.params) for t in a.tasks()]
            == [(t.key_str, t.seed_key, t.params) for t in b.tasks()])


def test_members(tmp_path):
    job = _job(tmp_path, STANDARD)
    m = job.members()
    assert m[(2, 16, 0.1)] == 4 and m[(2, 24, 0.3)] == 3 and m[(2, 16, 1e-05)] == 2
    assert sum(m.values()) == job.n_tasks == len(job.tasks())
    rt = _job(tmp_path, RT, "rt.yaml")
    # M values: the control
    assert set(rt.members()) == {(2, 8, 0.8), (2, 8, 0.9), (2, 8, 1.0), (2, 16, 0.8), (2, 16, 0.9),
                                 (2, 16, 1.0), (2, 16, 1.7), (2, 16, 1.9), (2, 16, 1.87654321)}


def test_member_ensemble(tmp_path):
    job = _job(tmp_path, RT)
    e0, e1 = job.ensembles
    assert job.member_ensemble(2, 16, 1.7) is e1 and job.member_ensemble(2, 16, 0.9) is e0
    assert job.member_ensemble(2, 16, 1.5) is e1  # a new value: the nearest one's (1.7)
    assert job.member_ensemble(2, 16, 1.2) is e0  # nearest 1.0
    assert job.member_ensemble(2, 8, 1.9) is e0  # only e0 has L = 8
    assert job.member_ensemble(2, 32, 1.0) is None and job.member_ensemble(3, 8, 1.0) is None
    assert job.member_stop(2, 16, 1.5) == "dn_final" and job.member_stop(2, 32, 1.0) == job.stop


def test_with_members(tmp_path):
    job = _job(tmp_path, RT)
    m = job.members()
    m[(2, 16, 1.5)] = 4  # next to the R = 0.5 ensemble
    m[(2, 16, 1.2)] = 4  # next to the R = 0.3 ensemble
    m[(2, 32, 1.0)] = 1  # an L the job lacks: the first ensemble's R, the job's stop
    new = job.with_members(m, tmp_path / "new.yaml", "a header\n\nline 3")
    by = {(t.key[1], t.key[3]): t.params for t in new.tasks()}
    assert by[(16, 1.5)].R == by[(16, 1.7)].R == 0.5 and by[(16, 1.5)].stop == "dn_final"
    assert by[(16, 1.2)].R == by[(16, 0.9)].R == 0.3 and by[(16, 1.2)].stop == job.stop
    assert by[(32, 1.0)].R == 0.3 and by[(32, 1.0)].stop == job.stop
    assert new.members() == m and new.model_hash() == job.model_hash() and new.output == job.output
    assert {t.key_str for t in job.tasks()} < {t.key_str for t in new.tasks()}
    assert new.text.startswith("# a header\n#\n# line 3\n") and new.source == str(tmp_path / "new.yaml")
    # one ensemble per (dim, L, samples, stop, R)
    groups = {(e.dim, e.L, tuple(e.samples.values()), e.stop, e.R) for e in new.ensembles}
    assert len(groups) == len(new.ensembles)
    with pytest.raises(JobError, match="M"):  # validated as a job file's entries are
        job.with_members({(2, 16, -1.0): 1}, tmp_path / "bad.yaml")


@pytest.mark.parametrize("text", [STANDARD, RT], ids=["standard", "random_thresholds_float32"])
def test_to_yaml_round_trip(tmp_path, text):
    job = _job(tmp_path, text)
    sub = tmp_path / "sub"
    sub.mkdir()
    for path in (tmp_path / "again.yaml", sub / "again.yaml"):
        path.write_text(job.to_yaml(path))
        back = load_job(path)
        assert _same(dataclasses.replace(back, text=job.text, source=job.source), job)
        m = dict(job.members())
        m[next(iter(m))] += 5
        new = job.with_members(m, path, "refined")
        path.write_text(new.text)
        assert _same(load_job(path), new)
