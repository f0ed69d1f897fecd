"""Files written by hpcepm 0.1 still open, resume, extend and merge (fixtures in tests/data/v0_1/).

The fixtures were written by the 0.1 code from jobs/smoke.yaml (its text is their job_yaml attribute;
output `smoke.h5` relative to the job file): smoke.h5 complete (12 tasks), smoke_partial.h5 with 5 of
the 12 rows done, smoke.shard{0,1}of2.h5 the two shards of `--shard i/2`. 0.1 files have a tasks/threads
column where current files have the root attribute threads (hpcepm/results/schema.py).
"""

from __future__ import annotations

import json
import shutil
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data" / "v0_1"
RUN = {"wall_s", "cpu_s", "rank", "host", "attempts"}


@pytest.fixture(autouse=True)
def _keep_signal_handlers():
    """The in-process campaign installs its stop handlers; give pytest its own back."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)}
    yield
    for s, h in handlers.items():
        signal.signal(s, h)


def _datasets(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {f"{g}/{n}": f[g][n][...] for g in ("obs", "tasks") for n in f[g]}


def assert_same_data(path: Path, ref: Path, ignore: set[str] = frozenset()) -> None:
    """Every obs/* and tasks/* dataset of `ref` but the run columns is in `path`, bitwise equal."""
    a, b = _datasets(path), _datasets(ref)
    names = {n for n in b if n.split("/")[1] not in RUN} - set(ignore)
    assert names <= set(a), sorted(names - set(a))
    for n in sorted(names):
        assert a[n].dtype == b[n].dtype and a[n].shape == b[n].shape, n
        assert a[n].tobytes() == b[n].tobytes(), n
    # Nothing more, but the outputs declared after 0.1 (not required: a reopened file gains their columns).
    from hpcepm.model import outputs

    later = {f"{o.group}/{o.name}" for o in outputs.declared() if not o.required}
    assert {n for n in a if n.split("/")[1] not in RUN} - set(ignore) - later == names


def _campaign(*argv: str) -> int:
    from hpcepm.cli.campaign import main

    return main([*argv, "--log-every", "60"])


def _job_here(d: Path) -> Path:
    job = d / "smoke.yaml"
    shutil.copyfile(REPO / "jobs" / "smoke.yaml", job)
    return job


def test_fixtures_are_0_1_files():
    for name in ("smoke.h5", "smoke_partial.h5", "smoke.shard0of2.h5", "smoke.shard1of2.h5"):
        with h5py.File(DATA / name, "r") as f:
            assert "threads" in f["tasks"] and "threads" not in f.attrs, name
            assert f.attrs["hpcepm_version"].startswith("0.1"), name
    with h5py.File(DATA / "smoke_partial.h5", "r") as f:
        assert f["tasks/status"][:].tolist() == [1] * 5 + [0] * 7


def test_resume_a_0_1_file(tmp_path):
    """The current campaign finishes smoke_partial.h5 into what 0.1 wrote for the whole job."""
    out = tmp_path / "smoke.h5"
    shutil.copyfile(DATA / "smoke_partial.h5", out)
    before = _datasets(out)
    assert _campaign(str(_job_here(tmp_path))) == 0
    assert_same_data(out, DATA / "smoke.h5")
    after = _datasets(out)
    for n in ("tasks/wall_s", "tasks/host", "tasks/attempts"):  # the 5 rows done by 0.1 are untouched
        assert after[n][:5].tobytes() == before[n][:5].tobytes(), n
    assert (after["tasks/attempts"][5:] == 1).all()
    with h5py.File(out, "r") as f:
        assert "threads" not in f.attrs  # its layout stays 0.1's


def test_extend_a_0_1_file_fills_its_threads_column(tmp_path):
    """New tasks appended to a 0.1 file get their tasks/threads entries; old rows keep their bits."""
    from hpcepm.results import read_table

    out = tmp_path / "smoke.h5"
    shutil.copyfile(DATA / "smoke.h5", out)
    job = _job_here(tmp_path)
    job.write_text(job.read_text().replace("samples: 2", "samples: 3"))
    assert _campaign(str(job)) == 0
    t, old = read_table(out), read_table(DATA / "smoke.h5")
    assert t["tasks/status"].tolist() == [1] * 18
    assert t["tasks/threads"].tolist() == [1] * 18
    for n, v in old.items():
        if n != "grid/gamma" and n.split("/")[1] not in RUN:
            assert t[n][:12].tobytes() == v.tobytes(), n
    assert (t["tasks/sample"][12:] == 2).all()


def test_merge_0_1_shards(tmp_path, capsys):
    """hpcepm-merge of the two 0.1 shards gives 0.1's unsharded data, in the current layout."""
    from hpcepm.cli.merge import main

    shards = []
    for i in range(2):
        shards.append(tmp_path / f"smoke.shard{i}of2.h5")
        shutil.copyfile(DATA / shards[-1].name, shards[-1])
    out = tmp_path / "merged.h5"
    assert main([str(out), *map(str, shards)]) == 0
    assert "12/12 task(s) done from 2 shard file(s)" in capsys.readouterr().out
    assert_same_data(out, DATA / "smoke.h5", ignore={"tasks/threads"})
    with h5py.File(out, "r") as f, h5py.File(DATA / "smoke.h5", "r") as g:
        assert "threads" not in f["tasks"]
        assert f.attrs["threads"] == 1 and set(g["tasks/threads"][:].tolist()) == {1}
        for k in ("job_yaml", "seed", "dgamma", "gamma_max", "variant"):
            assert f.attrs[k] == g.attrs[k], k
        # A merge writes a new file: it carries today's model hash (threads left out), which still
        # accepts 0.1's hash of the same model, so the merged file resumes and extends either way.
        from hpcepm.job import parse_job

        job = parse_job(str(g.attrs["job_yaml"]), tmp_path)
        assert f.attrs["job_hash"] == job.model_hash() != g.attrs["job_hash"]
        assert job.accepts_hash(str(g.attrs["job_hash"]))
        assert [Path(m["file"]).name for m in json.loads(f.attrs["merged_from"])] == [p.name for p in shards]


def test_status_and_analyze_read_0_1_files(tmp_path, capsys):
    from hpcepm.cli.analyze import main as analyze

    assert _campaign("--status", str(DATA / "smoke_partial.h5")) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2].split() == ["all", "12", "5", "0", "7", "0", "0", "0"]  # 0.1 files: no stopped row
    out = tmp_path / "report"
    assert analyze([str(DATA / "smoke.h5"), "--out", str(out), "--bootstrap", "20", "--no-figures"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["tasks"] == {"total": 12, "done": 12} and len(s["points"]) == 6
