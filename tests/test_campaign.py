"""hpcepm-campaign under real mpirun: determinism over -n, kill -9 and SIGTERM/SIGUSR1 resume, extension,
refusal of a changed model, CLI validation (exit 2, nothing created), --status."""

from __future__ import annotations

import json
import math
import os
import random
import re
import shutil
import signal
import sys
import time
from pathlib import Path

import h5py
import mpi_helpers as mh
import numpy as np
import pytest

from hpcepm.campaign.progress import Progress, hms
from hpcepm.cli import campaign
from hpcepm.cli.common import EXIT_FAILED, EXIT_INTERRUPTED
from hpcepm.job.tasks import shard_output
from hpcepm.results import hdf5 as st

SMOKE = (mh.REPO / "jobs" / "smoke.yaml").read_text()
# Columns that must be bitwise equal whatever -n, the order or interruptions (not wall/cpu/rank/host).
MUST = ("dim", "L", "R", "M", "sample", "seed_key", "status", "triggers", "steps", "events",
        "fft_steps", "sparse_steps", "residual_mean_stress", "residual_line_means", "fft_switch")
MEDIUM = """name: medium
variant: standard
seed: 11
gamma_max: 1.0
dgamma: 0.02
threads: 1
output: {output}
ensembles:
  - dim: 2
    L: [8, 16, 32]
    R: {R}
    samples: {samples}
"""
# Two tasks of a few seconds each: long enough to be signalled mid-run.
LONG = """name: long
variant: standard
seed: 7
gamma_max: 3.0
dgamma: 0.02
threads: 1
output: {output}
ensembles:
  - dim: 2
    L: [192]
    R: [0.5]
    samples: 2
"""


smoke_job = mh.smoke_job


def write(d: Path, text: str, name: str = "job.yaml") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_text(text)
    return d / name


def rows_by_key(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per task key, the MUST columns and every obs/* entry of that row."""
    with h5py.File(path, "r") as f:
        cols = {f"tasks/{c}": f["tasks"][c][...] for c in MUST}
        cols.update({f"obs/{k}": f["obs"][k][...] for k in f["obs"]})
        keys = st._file_keys(f)
    return {k: {c: v[i] for c, v in cols.items()} for i, k in enumerate(keys)}


def assert_rows_equal(a: Path, b: Path, keys=None) -> None:
    ra, rb = rows_by_key(a), rows_by_key(b)
    keys = set(ra) if keys is None else set(keys)
    assert keys <= set(rb)
    for k in sorted(keys):
        for c in ra[k]:
            assert ra[k][c].tobytes() == rb[k][c].tobytes(), f"{k} {c}: {ra[k][c]} != {rb[k][c]}"


def ok(r) -> str:
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout + r.stderr


@pytest.fixture(scope="module")
def smoke_ref(tmp_path_factory) -> Path:
    """The smoke job run by one plain process (no mpirun)."""
    d = tmp_path_factory.mktemp("smoke_ref")
    ok(mh.run_campaign(None, str(smoke_job(d))))
    return d / "out.h5"


@pytest.fixture(scope="module")
def medium_ref(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("medium_ref")
    ok(mh.run_campaign(None, str(write(d, MEDIUM.format(output="ref.h5", R="[0.3, 0.6, 0.9]", samples=4)))))
    return d / "ref.h5"


@pytest.fixture(scope="module")
def long_ref(tmp_path_factory) -> Path:
    """LONG run by one plain process: the reference of both signal tests (a job of fewer samples has the
    same first rows: a task's seed depends on the job's seed and the task's key only)."""
    d = tmp_path_factory.mktemp("long_ref")
    ok(mh.run_campaign(None, str(write(d, LONG.format(output="ref.h5"))), timeout=600))
    return d / "ref.h5"


@pytest.mark.mpi
@pytest.mark.parametrize("n, extra", [(1, {}), (2, {}), (3, {}), (3, {"HPCEPM_SERIAL_WRITER": "1"})],
                         ids=["n1", "n2", "n3", "n3-rank0-writer"])
def test_rows_bitwise_equal_for_any_n(tmp_path, smoke_ref, n, extra):
    job = smoke_job(tmp_path)
    log = ok(mh.run_campaign(n, str(job), **extra))
    out = tmp_path / "out.h5"
    assert_rows_equal(smoke_ref, out)
    t = st.read_table(out)
    assert (t["tasks/status"] == st.DONE).all() and (t["tasks/attempts"] == 1).all()
    ranks = set(t["tasks/rank"].tolist())
    assert ranks == {0} if n == 1 else ranks <= set(range(1, n))
    assert (t["tasks/host"] != b"").all() and (t["tasks/wall_s"] > 0).all()
    if extra:
        assert "rank 0 writes every row" in log
    with h5py.File(out, "r") as f:
        lib = json.loads(f.attrs["versions"])["mpi_library"]
        assert lib.startswith("Open MPI v") if mh.mpirun_is_openmpi() else lib not in ("", "not initialized")
    assert not (tmp_path / "out.h5.ckpt").exists()


def test_status_output(smoke_ref, capsys):
    assert campaign.main(["--status", str(smoke_ref)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{smoke_ref}: job 'smoke'")
    assert out[1].split() == ["D", "L", "total", "done", "stopped", "pending", "checkpointed", "failed",
                              "ckpt_files"]
    assert out[2].split() == ["2", "8", "6", "6", "0", "0", "0", "0", "0"]
    assert out[3].split() == ["2", "12", "6", "6", "0", "0", "0", "0", "0"]
    assert out[4].split() == ["all", "12", "12", "0", "0", "0", "0", "0"]


def test_status_errors(tmp_path, capsys):
    assert campaign.main(["--status", str(tmp_path / "missing.h5")]) == 2
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"junk")
    assert campaign.main(["--status", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "not a readable result file" in err


def test_shard_output_convention():
    """shard i of n writes <stem>.shard{i}of{n}<suffix>."""
    assert shard_output("/a/results.h5", 0, 4) == Path("/a/results.shard0of4.h5")


@pytest.mark.mpi
def test_shards_cover_the_job(tmp_path, smoke_ref):
    job = smoke_job(tmp_path)
    for i in range(2):
        ok(mh.run_campaign(None, str(job), "--shard", f"{i}/2"))
    a, b = rows_by_key(tmp_path / "out.shard0of2.h5"), rows_by_key(tmp_path / "out.shard1of2.h5")
    assert not set(a) & set(b) and len(a) + len(b) == 12 and abs(len(a) - len(b)) <= 1
    assert_rows_equal(tmp_path / "out.shard0of2.h5", smoke_ref)
    assert_rows_equal(tmp_path / "out.shard1of2.h5", smoke_ref)
    assert not (tmp_path / "out.h5").exists()


BAD_JOBS = {
    "unknown key": ("samples: 2", "sampels: 2", "sampels"),
    "wrong type": ("L: [8, 12]", "L: [8, twelve]", "L"),
    "out of range": ("R: [0.3, 0.6, 0.9]", "R: [-0.3, 0.6]", "R"),
    "bad grid": ("dgamma: 0.02", "dgamma: 0.07", "gamma_max"),
}


@pytest.mark.parametrize("case", sorted(BAD_JOBS))
def test_invalid_job_exits_2_and_creates_nothing(tmp_path, case):
    old, new, key = BAD_JOBS[case]
    job = smoke_job(tmp_path, **{old: new})
    assert new in job.read_text()
    r = mh.run_campaign(None, str(job))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "hpcepm-campaign: error:" in r.stderr and key in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.yaml"]


@pytest.mark.parametrize(
    "args, msg",
    [
        ([], "job file is required"),
        (["{d}/nonexistent.yaml"], "nonexistent.yaml"),
        (["{job}", "--shard", "2/2"], "shard"),
        (["{job}", "--shard", "one/2"], "shard"),
        (["{job}", "--log-every", "0"], "--log-every"),
        (["{job}", "--log-every", "soon"], "--log-every"),
        (["{job}", "--status", "{d}/x.h5"], "--status"),
        (["{job}", "--bogus"], "--bogus"),
    ],
    ids=["no-job", "missing-job", "shard-range", "shard-syntax", "log-every-0", "log-every-type",
         "status-and-job", "unknown-option"],
)
def test_bad_command_line_exits_2_and_creates_nothing(tmp_path, args, msg):
    job = smoke_job(tmp_path)
    argv = [a.format(d=tmp_path, job=job) for a in args]
    r = mh.run_campaign(None, *argv)
    assert r.returncode == 2, r.stdout + r.stderr
    assert msg in r.stderr and "error" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.yaml"]


@pytest.mark.mpi
def test_invalid_job_under_mpirun_exits_2_once(tmp_path):
    job = smoke_job(tmp_path, **{"samples: 2": "sampels: 2"})
    r = mh.run_campaign(2, str(job))
    assert r.returncode == 2
    assert r.stderr.count("hpcepm-campaign: error:") == 1  # rank 0 speaks for all
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.yaml"]


@pytest.mark.mpi
def test_changed_model_is_refused_untouched(tmp_path, smoke_ref):
    out = tmp_path / "out.h5"
    shutil.copy2(smoke_ref, out)
    data, mtime = out.read_bytes(), out.stat().st_mtime_ns
    for n, change in ((None, {"seed: 20220421": "seed: 1"}), (2, {"dgamma: 0.02": "dgamma: 0.01"})):
        job = smoke_job(tmp_path, **change)
        r = mh.run_campaign(n, str(job))
        assert r.returncode == 2, r.stdout + r.stderr
        assert "another model" in r.stderr and "job_hash" in r.stderr
        assert out.read_bytes() == data and out.stat().st_mtime_ns == mtime
        assert sorted(p.name for p in tmp_path.iterdir()) == ["job.yaml", "out.h5"]


@pytest.mark.mpi
def test_extension_appends_rows_and_keeps_old_ones(tmp_path, medium_ref):
    small = write(tmp_path, MEDIUM.format(output="out.h5", R="[0.3, 0.9]", samples=2))
    ok(mh.run_campaign(2, str(small)))
    out = tmp_path / "out.h5"
    before = st.read_table(out)
    n0 = before["tasks/status"].shape[0]
    full = write(tmp_path, MEDIUM.format(output="out.h5", R="[0.3, 0.6, 0.9]", samples=4))
    log = ok(mh.run_campaign(3, str(full)))
    assert f"by {36 - n0} new task(s)" in log
    after = st.read_table(out)
    assert after["tasks/status"].shape[0] == 36 and (after["tasks/status"] == st.DONE).all()
    for k, v in before.items():  # the old rows are untouched, timings and hosts included
        if k != "grid/gamma":
            assert after[k][:n0].tobytes() == v.tobytes(), k
    assert (after["tasks/attempts"] == 1).all()
    assert_rows_equal(medium_ref, out)


def _done_count(out: Path) -> int:
    try:
        with h5py.File(out, "r", locking=False) as f:
            return int((f["tasks/status"][:] == st.DONE).sum())
    except (OSError, KeyError):
        return 0


@pytest.mark.mpi
@pytest.mark.slow
def test_kill9_of_whole_mpirun_then_resume(tmp_path, medium_ref):
    """kill -9 of every process of the run at seeded random moments (first during start-up/creation,
    then after a random number of further rows); after each the file opens and its done rows equal the
    uninterrupted run; a rerun completes it bitwise equal."""
    job = write(tmp_path, MEDIUM.format(output="out.h5", R="[0.3, 0.6, 0.9]", samples=4))
    out = tmp_path / "out.h5"
    rng = random.Random(20260421)
    ref = rows_by_key(medium_ref)
    done_counts = []
    for attempt in range(3):
        before = _done_count(out) if out.exists() else 0
        proc = mh.start_campaign(3, str(job), log=tmp_path / f"kill{attempt}.log")
        if attempt == 0:
            time.sleep(rng.uniform(0.2, 1.2))
        else:
            target = before + rng.randint(1, max(1, (36 - before) // 2))
            while proc.poll() is None and _done_count(out) < target:
                time.sleep(0.005)
        mh.kill_all(proc, signal.SIGKILL)
        mh.wait_gone(proc)
        if out.exists():
            rows = rows_by_key(out)
            done = [k for k, r in rows.items() if r["tasks/status"] == st.DONE]
            for k in done:
                for c, v in rows[k].items():
                    assert v.tobytes() == ref[k][c].tobytes(), (k, c)
            done_counts.append(len(done))
    print("done rows after each kill:", done_counts)
    assert any(0 < d < 36 for d in done_counts), done_counts  # a kill landed mid-run
    log = ok(mh.run_campaign(2, str(job)))
    assert "finished:" in log
    assert_rows_equal(medium_ref, out)


def _stopped_workers(markers: list[Path], proc, log: Path, timeout: float = 300) -> list[int]:
    """Wait until every worker has stopped itself at its first row write (tests/fault_inject.py, the
    markers hold their pids); a hang guard only: they get there however loaded the machine is."""
    t0 = time.monotonic()
    while not all(m.exists() for m in markers):
        assert proc.poll() is None, f"the run ended before it was signalled:\n{log.read_text()}"
        assert time.monotonic() - t0 < timeout, "tasks did not start"
        time.sleep(0.02)
    return [int(m.read_text()) for m in markers]


@pytest.mark.mpi
@pytest.mark.slow
def test_signals_checkpoint_and_resume(tmp_path, long_ref):
    """SIGTERM to the ranks (what srun does) and SIGUSR1 to mpirun (forwarded) mid-task: exit 3 soon,
    checkpoints on disk, status 3; each rerun resumes from them; the end result equals an uninterrupted
    run; the master does not spin; a second campaign on the same output is refused meanwhile.
    Mid-task by construction: each of the two workers, given one task each (scheduler.WINDOW set to 1
    in the ranks, else the first one ready would hold both), stops itself (tests/fault_inject.py) right
    after its first row write (its task's attempts); the run is signalled and only then continued."""
    job = write(tmp_path, LONG.format(output="out.h5"))
    out = tmp_path / "out.h5"
    ckpt = tmp_path / "out.h5.ckpt"
    for attempt, how in ((1, "ranks"), (2, "mpirun")):
        log_path = tmp_path / f"run{attempt}.log"
        markers = [tmp_path / f"stopped{attempt}-{r}" for r in (1, 2)]
        rules = [{"call": "pwrite", "path": r"/out\.h5$", "rank": r, "times": 1, "do": "stop",
                  "marker": str(m)} for r, m in zip((1, 2), markers, strict=True)]
        proc = mh.start_injected(3, str(job), log=log_path, rules=rules,
                                 consts={"hpcepm.campaign.scheduler.WINDOW": 1})
        workers = _stopped_workers(markers, proc, log_path)
        t = st.read_table(out)
        assert (t["tasks/attempts"] == attempt).all() and (t["tasks/status"] != st.DONE).all()
        if attempt == 1:  # a second campaign on the same output is refused while this one runs
            r = mh.run_campaign(None, str(job))
            assert r.returncode == 2 and "in use by another campaign" in r.stderr, r.stderr
        t0 = time.monotonic()
        if how == "ranks":
            for pid in mh.rank_pids(proc):
                os.kill(pid, signal.SIGTERM)
        else:
            proc.send_signal(signal.SIGUSR1)
        t1 = time.monotonic()  # the master has sent its "interrupt" once it logs the signal
        while "received: no new tasks" not in log_path.read_text():
            assert proc.poll() is None and time.monotonic() - t1 < 120, log_path.read_text()
            time.sleep(0.02)
        for pid in workers:
            os.kill(pid, signal.SIGCONT)
        rc = mh.wait_gone(proc)
        took = time.monotonic() - t0
        log = log_path.read_text()
        assert rc == EXIT_INTERRUPTED, log
        assert took < 15, log
        assert "checkpoint saved" in log and "rerun the same command" in log
        if attempt == 2:
            assert "from its checkpoint" in log
        t = st.read_table(out)
        saved = st.checkpoint_keys(out)
        assert len(saved) >= 1 and (t["tasks/status"] == st.CHECKPOINTED).sum() == len(saved)
        assert (t["tasks/status"] != st.PENDING).all()
        lines = st.format_summary(st.summary(out)).splitlines()
        assert lines[2].split()[-1] == str(len(saved))
    r = mh.run_campaign(2, str(job))
    log = ok(r)
    m = re.search(r"\((\d+) resumed from checkpoints\)", log)
    assert m and int(m.group(1)) == len(saved), log
    assert log.count("from its checkpoint at gamma=") == len(saved)
    assert_rows_equal(long_ref, out)
    assert not ckpt.exists()
    t = st.read_table(out)
    assert (t["tasks/attempts"] >= 2).any() and (t["tasks/status"] == st.DONE).all()
    cpu = re.search(r"master CPU ([\d.e+-]+) s of ([\d.e+-]+) s wall", log)
    assert cpu and float(cpu.group(1)) < 0.01 * float(cpu.group(2)) + 0.05, log  # README: well under 1 %
    assert math.isfinite(float(cpu.group(2)))


@pytest.mark.mpi
@pytest.mark.slow
def test_periodic_checkpoint_survives_kill9_of_whole_run(tmp_path, long_ref):
    """--checkpoint-every S saves a running task's state every S s (its row stays pending): after a kill -9
    of every process the rerun continues the task from that state, and the row equals an uninterrupted
    run's bit for bit (LONG's first row: the same task)."""
    text = LONG.replace("samples: 2", "samples: 1")
    job = write(tmp_path, text.format(output="out.h5"))
    out, ckpt = tmp_path / "out.h5", tmp_path / "out.h5.ckpt"
    proc = mh.start_campaign(2, str(job), "--checkpoint-every", "0.3", log=tmp_path / "run1.log")
    t0 = time.monotonic()
    while not list(ckpt.glob("*.npz")) and time.monotonic() - t0 < 60:
        assert proc.poll() is None, (tmp_path / "run1.log").read_text()
        time.sleep(0.05)
    mh.kill_all(proc)
    mh.wait_gone(proc)
    assert list(ckpt.glob("*.npz")), "no periodic checkpoint was written"
    assert (st.read_table(out)["tasks/status"] == st.PENDING).all()
    log = ok(mh.run_campaign(2, str(job)))
    assert "(1 resumed from checkpoints)" in log and "from its checkpoint at gamma=" in log, log
    assert len(rows_by_key(out)) == 1
    assert_rows_equal(out, long_ref)  # its one row equals the reference's row of the same key
    assert not ckpt.exists()


@pytest.mark.mpi
def test_bad_checkpoint_every_exits_2(tmp_path):
    job = smoke_job(tmp_path)
    r = mh.run_campaign(None, str(job), "--checkpoint-every", "-1")
    assert r.returncode == 2 and "--checkpoint-every must be" in r.stderr, r.stderr
    assert not (tmp_path / "out.h5").exists()


@pytest.mark.mpi
def test_failed_tasks_exit_1_and_are_retried(tmp_path):
    """An engine error fails its task (status 2, exit 1), not the campaign; a rerun retries it."""
    job = smoke_job(tmp_path, **{"threads: 1": "threads: 1\nmax_avalanche_steps: 1"})
    for attempt, n in ((1, None), (2, 2)):
        r = mh.run_campaign(n, str(job))
        assert r.returncode == EXIT_FAILED, r.stdout + r.stderr
        assert "runaway avalanche" in r.stderr and "12 task(s) failed" in r.stderr
        t = st.read_table(tmp_path / "out.h5")
        assert (t["tasks/status"] == st.FAILED).all() and (t["tasks/attempts"] == attempt).all()


def test_progress_rate_and_eta_convention():
    """rate = tasks done this run / elapsed; ETA = elapsed * predicted engine s left / engine s done,
    a size not measured yet predicted from the nearest measured one by (cost ratio)^ETA_COST_EXPONENT."""
    p = Progress(total={(2, 8): 4, (2, 16): 2}, done={(2, 8): 1}, left={(2, 8): 3, (2, 16): 2},
                          cost={(2, 8): 1.0, (2, 16): 16.0}, every_s=10, tty=False, start=100.0)
    assert p.line(now=101.0).startswith("1/6 done (17%), 0 samples/s, ETA ?")
    p.task_done((2, 16), 8.0)
    # left: 3 x L=8 predicted 8 * (1/16)^0.75 = 1 s each, 1 x L=16 at 8 s: 11 s; 8 s took 40 s -> 55 s
    assert p.line(now=140.0) == "2/6 done (33%), 0.025 samples/s, ETA 0:55 | L=8:1/4 L=16:1/2"
    p.task_done((2, 8), 2.0)
    # measured now: L=8 at 2 s: 2 x 2 + 1 x 8 = 12 s left; 10 s done in 40 s -> 48 s
    assert p.line(now=140.0) == "3/6 done (50%), 0.05 samples/s, ETA 0:48 | L=8:2/4 L=16:1/2"
    p.total[(3, 8)] = 1
    assert "| 2D L=8:2/4 2D L=16:1/2 3D L=8:0/1" in p.line(now=140.0)
    assert hms(3725) == "1:02:05"


def test_unusable_checkpoint_is_dropped(tmp_path, smoke_ref):
    """A checkpoint the engine cannot load (another engine version...) restarts the task from scratch."""
    from hpcepm.job.jobfile import load_job

    job = smoke_job(tmp_path)
    j = load_job(job)
    task = j.tasks()[0]
    st.save_checkpoint(tmp_path / "out.h5", task.key, {"junk": np.zeros(3)}, j.model_hash())
    log = ok(mh.run_campaign(None, str(job)))
    assert f"checkpoint of {task.key_str} unusable" in log and "(0 resumed from checkpoints)" in log
    assert_rows_equal(smoke_ref, tmp_path / "out.h5")
    assert not (tmp_path / "out.h5.ckpt").exists()


@pytest.mark.mpi
def test_snapshots_and_avalanches_under_mpi(tmp_path):
    """A job asking for snapshots and avalanche lists: workers write them (mpio), equal to the engine's."""
    from hpcepm.job.jobfile import load_job
    from hpcepm.model.engine import run

    job = smoke_job(tmp_path, **{"threads: 1": "threads: 1\nsnapshots: [0.2, 0.4]\navalanches: true"})
    ok(mh.run_campaign(2, str(job)))
    out = tmp_path / "out.h5"
    tasks = load_job(job).tasks()
    with h5py.File(out, "r") as f:
        keys = st._file_keys(f)
        sg = f["snapshots"]
        np.testing.assert_array_equal(sg["gamma"][:], [0.2, 0.4])
        for t in (tasks[0], tasks[-1]):
            res = run(t.params, t.seed)
            row = keys.index(t.key_str)
            L = t.key[1]
            rows = sg[f"rows_D2_L{L}"][:]
            got = sg[f"counts_D2_L{L}"][int(np.nonzero(rows == row)[0][0])]
            assert got.tobytes() == res.snapshot_counts.reshape(2, L * L).astype("i4").tobytes()
            assert st.read_avalanches(out, t.key).tobytes() == res.avalanches.tobytes()


def _signal_until_gone(proc, pids) -> int:
    """SIGTERM every 10 ms to pids() until the run is gone; returns how many rounds were sent."""
    rounds = 0
    while proc.poll() is None:
        for pid in pids():
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        rounds += 1
        time.sleep(0.01)
    mh.wait_gone(proc)
    return rounds


@pytest.mark.parametrize("n", [None, pytest.param(2, marks=pytest.mark.mpi)], ids=["solo", "n2"])
def test_sigterm_after_the_last_task_keeps_exit_0(tmp_path, smoke_ref, n):
    """SIGTERM to every rank, every 10 ms from the moment the file says every task is done until the
    run is gone (its close, its MPI_Finalize, the interpreter's teardown): exit 0, the file complete.
    (Before the handlers were kept to the end, Python's teardown restored the default action: 143.)"""
    job = smoke_job(tmp_path)
    out = tmp_path / "out.h5"
    proc = mh.start_campaign(n, str(job), log=tmp_path / "run.log")
    t0 = time.monotonic()
    while _done_count(out) < 12:
        assert proc.poll() is None, (tmp_path / "run.log").read_text()
        assert time.monotonic() - t0 < 120
        time.sleep(0.002)
    rounds = _signal_until_gone(proc, lambda: [proc.pid] if n is None else mh.rank_pids(proc))
    log = (tmp_path / "run.log").read_text()
    assert rounds >= 1
    assert proc.returncode == 0, log
    assert "finished: 12 task(s) done this run" in log and "interrupted" not in log
    assert_rows_equal(smoke_ref, out)
    assert (st.read_table(out)["tasks/status"] == st.DONE).all()


def test_exit_code_of_a_finished_file_ignores_a_late_stop(tmp_path, smoke_ref):
    """exit_code(left, interrupted): 0 when no task of the job is left in the file, stop or not; else 3
    after a stop, 1 without (failed tasks)."""
    from hpcepm.campaign import setup

    job = smoke_job(tmp_path / "job")
    plan = setup.prepare(str(job), None, 0.0, 1)
    shutil.copy2(smoke_ref, tmp_path / "job" / "out.h5")
    store = st.open_store(plan.output, plan.info, plan.tasks)
    store.close()
    assert setup.tasks_left(store, plan.tasks) == 0
    assert campaign.exit_code(0, interrupted=True) == 0 and campaign.exit_code(0, interrupted=False) == 0
    fresh = setup.prepare(str(smoke_job(tmp_path / "fresh")), None, 0.0, 1)
    store = st.open_store(fresh.output, fresh.info, fresh.tasks)
    store.close()
    assert setup.tasks_left(store, fresh.tasks) == 12
    assert campaign.exit_code(12, interrupted=True) == EXIT_INTERRUPTED
    assert campaign.exit_code(12, interrupted=False) == EXIT_FAILED


def test_status_into_a_closed_pipe_ends_normally(smoke_ref):
    """`hpcepm-campaign --status F | head -0`: the reader is gone before the first line; exit 0 and no
    BrokenPipeError traceback."""
    import subprocess

    r_fd, w_fd = os.pipe()
    os.close(r_fd)
    try:
        p = subprocess.run(mh.campaign_cmd(None, "--status", str(smoke_ref)), stdout=w_fd,
                           stderr=subprocess.PIPE, text=True, env=mh.env(), cwd=mh.REPO, timeout=60)
    finally:
        os.close(w_fd)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr


RANK0_SCRIPT = """
from mpi4py import MPI
from hpcepm.tools.parallel import CollectiveError, agree, rank0
comm = MPI.COMM_WORLD
r = comm.Get_rank()
out = [rank0(comm, lambda: "shared"), rank0(comm, lambda: "mine", share=False)]
def bad():
    raise ValueError("bad job on rank 0")
for call in (lambda: rank0(comm, bad, (ValueError,)), lambda: agree(comm, KeyError("k") if r == 1 else None)):
    try:
        call()
    except Exception as exc:
        out.append(f"{type(exc).__name__}: {exc}")
import sys
open(f"{sys.argv[1]}/rank{r}.txt", "w").write(repr(out))
"""


@pytest.mark.mpi
def test_rank0_and_agree_under_mpirun(tmp_path):
    """rank0: rank 0's value on every rank (share=False: rank 0 only); its caught error re-raised on
    rank 0, CollectiveError with its text elsewhere. agree: every rank raises when one rank failed."""
    import subprocess

    script = tmp_path / "rank0.py"
    script.write_text(RANK0_SCRIPT)
    # Each rank writes its own file: two ranks' stdout lines can interleave on a loaded machine.
    p = subprocess.run(["mpirun", "-n", "2", sys.executable, str(script), str(tmp_path)], env=mh.env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    lines = {str(r): (tmp_path / f"rank{r}.txt").read_text() for r in (0, 1)}
    assert lines["0"] == str(["shared", "mine", "ValueError: bad job on rank 0",
                              "CollectiveError: rank 1: 'k'"])
    assert lines["1"] == str(["shared", None, "CollectiveError: bad job on rank 0", "KeyError: 'k'"])
