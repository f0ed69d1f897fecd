"""Declared outputs (hpcepm/model/outputs.py): the store, merge, reader and hpcepm-run files follow them.

The demonstration: a test-only observable, the final macroscopic stress sigma_end = mean(sigma_i) at
gamma_max, is added by *nothing but* its declaration and its computation from the finished engine state
(`SIGMA_END` below, registered for this process). A real campaign (hpcepm-campaign's main, in-process,
one process) then stores it, two shards of the job merge with it, and the analysis reader exposes it in
CampaignData.columns; the values equal an independent computation from the engine.
"""

from __future__ import annotations

import math
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest

from hpcepm.model import outputs

# The whole addition: a declaration and how the engine computes it (sigma_i = s_i + gamma in the engine).
SIGMA_END = outputs.Output(
    "sigma_end", "f8", "scalar", "obs", "1", "macroscopic stress mean(sigma_i) at gamma_max (test-only)",
    math.nan, compute=lambda sim: float(np.mean(sim.s)) + sim.gamma,
)

JOB = """name: outputs
variant: standard
seed: 99
gamma_max: 0.6
dgamma: 0.02
threads: 1
output: out.h5
ensembles:
  - dim: 2
    L: [8]
    R: [0.3, 0.9]
    samples: 2
"""


@pytest.fixture
def sigma_end():
    """SIGMA_END registered for the test only; the campaign's signal handlers undone afterwards."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)}
    outputs.register(SIGMA_END)
    try:
        yield SIGMA_END
    finally:
        outputs.unregister(SIGMA_END.name)
        for s, h in handlers.items():
            signal.signal(s, h)


def _campaign(job: Path, *args: str) -> None:
    from hpcepm.cli.campaign import main

    assert main([str(job), "--log-every", "60", *args]) == 0


def _expected(job: Path) -> dict[str, float]:
    """sigma_end of every task, from engine runs outside the campaign, store, merge and reader."""
    from hpcepm.job import load_job
    from hpcepm.model.engine import Simulation

    out = {}
    for t in load_job(job).tasks():
        sim = Simulation(t.params, t.seed)
        sim.advance()
        out[t.key_str] = float(sim.s.mean()) + t.params.gamma_max
    return out


def test_a_declared_observable_goes_through_campaign_merge_and_reader(tmp_path, sigma_end):
    from hpcepm.analysis.reader import read_results
    from hpcepm.cli.merge import main as merge_main
    from hpcepm.results import schema

    job = tmp_path / "job.yaml"
    job.write_text(JOB)
    _campaign(job)
    for i in range(2):
        _campaign(job, "--shard", f"{i}/2")
    shards = [tmp_path / f"out.shard{i}of2.h5" for i in range(2)]
    assert merge_main([str(tmp_path / "merged.h5"), *map(str, shards)]) == 0

    expected = _expected(job)
    for name in ("out.h5", "merged.h5"):
        path = tmp_path / name
        with h5py.File(path, "r") as f:
            ds = f["obs/sigma_end"]
            assert ds.attrs["long_name"] == SIGMA_END.long_name and ds.attrs["units"] == "1"
            keys = schema.file_keys(f)
            got = dict(zip(keys, ds[:].tolist(), strict=True))
            sigma_last = f["obs/sigma"][:, -1]
        assert got == expected, name  # bitwise: the same floats
        # the physics agrees: the last grid point of the stored curve is the same stress
        np.testing.assert_allclose([got[k] for k in keys], sigma_last, rtol=0, atol=1e-12)
        c = read_results([path])
        assert set(c.columns) == {c_.name for c_ in schema.output_columns()}  # obs/ and tasks/ values
        assert "sigma_end" in c.columns and c.columns["dn_max"] is c.dn_max
        by_key = {schema.key_str(k): v for k, v in zip(zip(c.dim, c.L, c.R, c.M, c.sample, strict=True),
                                                       c.columns["sigma_end"].tolist(), strict=True)}
        assert by_key == expected


def test_an_old_file_gains_the_column_when_reopened(tmp_path, sigma_end):
    """A file written before an output was declared: the reader fills it, a resumed campaign adds it."""
    from hpcepm.analysis.reader import read_results
    from hpcepm.results import schema

    job = tmp_path / "job.yaml"
    job.write_text(JOB.replace("samples: 2", "samples: 1"))
    outputs.unregister(sigma_end.name)
    _campaign(job)
    outputs.register(sigma_end)
    path = tmp_path / "out.h5"
    with h5py.File(path, "r") as f:
        assert "sigma_end" not in f["obs"]
    assert np.isnan(read_results([path]).columns["sigma_end"]).all()  # declared after: its fill
    job.write_text(JOB)  # two more samples: the resumed run computes sigma_end for them only
    _campaign(job)
    expected = _expected(job)
    c = read_results([path])
    keys = [schema.key_str(k) for k in zip(c.dim, c.L, c.R, c.M, c.sample, strict=True)]
    got = dict(zip(keys, c.columns["sigma_end"].tolist(), strict=True))
    assert all(math.isnan(got[k]) for k in got if k.endswith("_s0"))
    assert {k: v for k, v in got.items() if k.endswith("_s1")} == {
        k: v for k, v in expected.items() if k.endswith("_s1")}


def test_declarations_are_checked():
    with pytest.raises(ValueError, match="kind"):
        outputs.Output("x", "f8", "vector", "obs", "1", "x", math.nan, compute=lambda s: 0.0)
    with pytest.raises(ValueError, match="compute"):
        outputs.Output("x", "f8", "scalar", "obs", "1", "x", math.nan)
    with pytest.raises(ValueError, match="already declared"):
        outputs.register(outputs.Output("dn_max", "f8", "scalar", "obs", "1", "x", math.nan,
                                        compute=lambda s: 0.0))
    names = [o.name for o in outputs.declared()]
    assert len(names) == len(set(names))


def test_builtin_declarations_match_the_result():
    """Every built-in output is a Result attribute or counter, and the file column order is theirs."""
    from dataclasses import fields

    from hpcepm.model.sample import COUNTERS, Result
    from hpcepm.results import schema

    attrs = {f.name for f in fields(Result)}
    for o in outputs.BUILTIN:
        assert (o.name in attrs) if o.source == "attr" else (o.source == "counter" and o.name in COUNTERS)
    assert [c.name for c in schema.output_columns()][: len(outputs.BUILTIN)] == [o.name for o in
                                                                                  outputs.BUILTIN]


def test_hpcepm_run_files_carry_extras(tmp_path, sigma_end):
    """The one-sample files (results/single.py) write and read back a declared extra, both forms."""
    from hpcepm.model.engine import run
    from hpcepm.model.sample import SampleParams
    from hpcepm.results.single import read_run, write_result

    params = SampleParams(dim=2, L=8, R=0.5, gamma_max=0.6, dgamma=0.02)
    res = run(params, np.random.SeedSequence(4))
    assert abs(res.extra["sigma_end"] - res.sigma[-1]) < 1e-12
    for suffix in (".h5", ".json"):
        write_result(tmp_path / f"r{suffix}", params, 4, res)
        _, _, back = read_run(tmp_path / f"r{suffix}")
        assert back.extra == res.extra and back.dn_max == res.dn_max


def test_format_md_lists_every_declared_column():
    """docs/FORMAT.md's column table names every column of a new file (the declarations)."""
    import re

    from hpcepm.results import schema

    text = (Path(__file__).resolve().parents[1] / "docs" / "FORMAT.md").read_text()
    words = set(re.findall(r"[A-Za-z_]+", text))
    assert {c.name for c in schema.columns()} <= words
    assert "threads" in words and "tasks/threads" in text  # the root attribute, and 0.1's column
