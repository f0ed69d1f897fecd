"""The slurm/ scripts against a real single-node SLURM cluster on 127.0.0.1 (tests/slurm_cluster.py).

Each script is used as a user would: copied, its two EDIT lines changed (partition; environment), and
submitted with sbatch, sizes given on the command line. Results are compared bitwise with a plain
`mpirun -n 2 hpcepm-campaign` run of the same job file, every column but where/how long a task ran.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from slurm_cluster import SlurmCluster, SlurmError, ensure_installed, pid_gone

from hpcepm.cli.common import EXIT_INTERRUPTED
from hpcepm.job.tasks import shard_output
from hpcepm.results.hdf5 import ckpt_dir
from hpcepm.results.merge import RUN_COLUMNS


# the cluster tests; the static checks of the scripts run everywhere
def cluster_test(fn):
    return pytest.mark.slurm(pytest.mark.slow(fn))


REPO = Path(__file__).resolve().parents[1]
SLURM_DIR = REPO / "slurm"
VENV_BIN = Path(sys.executable).parent
MPI_ENV = {
    "OMPI_ALLOW_RUN_AS_ROOT": "1",
    "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
    "OMPI_MCA_rmaps_base_oversubscribe": "1",
}
# Long enough (about 6 tasks x 2 s on one worker) that a signal a few seconds in catches a task mid-run.
LONG_JOB = """\
name: tlimit
variant: standard
seed: 20260101
gamma_max: 40.0  # ~3 s per task: a wide margin for the time-limit signal to land mid-run
dgamma: 0.1
threads: 1
output: tlimit.h5
ensembles:
  - dim: 2
    L: [128]
    R: [0.3, 0.6, 0.9]
    samples: 2
"""


# ------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = ensure_installed()
    if reason is not None:
        pytest.skip(f"SLURM not available: {reason}")
    c = SlurmCluster(tmp_path_factory.mktemp("slurm"))
    c.start()
    try:
        yield c
    finally:
        c.stop()


def user_copy(name: str, dest: Path) -> Path:
    """slurm/<name> with its two EDIT lines changed the way the README tells a user to."""
    text = (SLURM_DIR / name).read_text()
    edit1 = [ln for ln in text.splitlines() if "# EDIT 1" in ln]
    edit2 = [ln for ln in text.splitlines() if "# EDIT 2" in ln]
    assert len(edit1) == 1 and edit1[0].startswith("#SBATCH "), f"{name}: one EDIT 1 #SBATCH line"
    assert len(edit2) == 1 and edit2[0].startswith("hpcepm_env() {"), f"{name}: one EDIT 2 line"
    text = text.replace(edit1[0], "#SBATCH --partition=debug")
    text = text.replace(edit2[0], f'hpcepm_env() {{ source "{VENV_BIN}/activate"; }}')
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / name
    out.write_text(text)
    return out


def job_dir(root: Path, name: str, text: str | None = None) -> Path:
    """A fresh directory holding one job file (jobs/smoke.yaml, or `text`) as job.yaml."""
    d = root / name
    d.mkdir(parents=True)
    (d / "job.yaml").write_text(text if text is not None else (REPO / "jobs" / "smoke.yaml").read_text())
    return d


def output_of(d: Path) -> Path:
    from hpcepm.job.jobfile import load_job

    return Path(load_job(d / "job.yaml").output)


def plain_run(d: Path, background: bool = False):
    """`mpirun -n 2 hpcepm-campaign job.yaml` outside SLURM: the reference file."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(MPI_ENV, PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}")
    cmd = ["mpirun", "-n", "2", str(VENV_BIN / "hpcepm-campaign"), "job.yaml"]
    with open(d / "reference.log", "wb") as log:  # a file, not a pipe: nobody reads it while it runs
        p = subprocess.Popen(cmd, cwd=d, env=env, stdout=log, stderr=subprocess.STDOUT)
    if background:
        return p
    return _finish(p, d)


def _finish(p: subprocess.Popen, d: Path, timeout: float = 300) -> None:
    p.wait(timeout=timeout)
    assert p.returncode == 0, f"reference run failed ({p.returncode}):\n{read(d / 'reference.log')[-3000:]}"


@pytest.fixture(scope="module")
def smoke_ref(tmp_path_factory) -> Path:
    d = job_dir(tmp_path_factory.mktemp("ref"), "smoke")
    plain_run(d)
    return output_of(d)


@pytest.fixture(scope="module")
def long_ref(tmp_path_factory):
    """The long job's reference, computed in the background: call the fixture's value to wait for it."""
    d = job_dir(tmp_path_factory.mktemp("ref"), "long", LONG_JOB)
    p = plain_run(d, background=True)

    def get() -> Path:
        _finish(p, d)
        return output_of(d)

    yield get
    if p.poll() is None:
        p.kill()
        p.wait()


# ------------------------------------------------------------------------------------------ helpers


def datasets(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(
            lambda name, obj: out.__setitem__(name, obj[...]) if isinstance(obj, h5py.Dataset) else None
        )
    return out


def assert_same_results(path: Path, ref: Path) -> None:
    """Every dataset bitwise equal, except the columns recording where and how long a task ran."""
    a, b = datasets(path), datasets(ref)
    assert sorted(a) == sorted(b)
    assert np.all(a["tasks/status"] == 1), f"{path}: not every task is done"
    for name in a:
        if name in RUN_COLUMNS:
            continue
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        assert a[name].tobytes() == b[name].tobytes(), f"{path}: {name} differs from the plain run"
    with h5py.File(path, "r") as f, h5py.File(ref, "r") as g:
        assert f.attrs["job_hash"] == g.attrs["job_hash"]


def state(rec: dict[str, str]) -> str:
    return rec["JobState"].split()[0]


def submit(
    cluster: SlurmCluster,
    script: Path,
    args: list[str],
    cwd: Path,
    sbatch_opts: list[str],
    env: dict[str, str] | None = None,
) -> str:
    return cluster.sbatch([*sbatch_opts, str(script), *args], cwd=cwd, env={**MPI_ENV, **(env or {})})


def wait_done(cluster: SlurmCluster, jid: str, timeout: float = 120) -> list[dict[str, str]]:
    return cluster.wait(jid, timeout=timeout)


def task_started(path: Path) -> bool:
    """Whether some row of the result file `path` has begun an attempt (read while it is written)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return bool((f["tasks/attempts"][:] >= 1).any())
    except (OSError, KeyError):
        return False


def wait_for(pred, timeout: float, what: str, poll: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def read(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


# ------------------------------------------------------------------------------------------ tests


@cluster_test
@pytest.mark.parametrize("launch", ["srun", "mpirun"])
def test_campaign_sbatch_equals_plain_mpirun(cluster, smoke_ref, tmp_path, launch):
    d = job_dir(tmp_path, "batch")
    script = user_copy("campaign.sbatch", tmp_path / "scripts")
    jid = submit(
        cluster, script, ["job.yaml"], d, ["--ntasks=2", "--cpus-per-task=1"], env={"HPCEPM_LAUNCH": launch}
    )
    (rec,) = wait_done(cluster, jid)
    log = read(d / f"hpcepm-hpcepm-{jid}.out")
    assert state(rec) == "COMPLETED" and rec["ExitCode"] == "0:0", f"{rec}\n{log}"
    assert "hpcepm-campaign exited with 0" in log, log
    assert "requeue" not in log, log
    assert_same_results(output_of(d), smoke_ref)


@cluster_test
def test_array_of_three_shards_then_merge_equals_plain_run(cluster, smoke_ref, tmp_path):
    d = job_dir(tmp_path, "array")
    arr = user_copy("array.sbatch", tmp_path / "scripts")
    mrg = user_copy("merge.sbatch", tmp_path / "scripts")
    aid = submit(cluster, arr, ["job.yaml", "3"], d, ["--array=0-2", "--cpus-per-task=1"])
    mid = submit(cluster, mrg, ["job.yaml", "3"], d, [f"--dependency=afterok:{aid}"])  # merge + analyze
    recs = wait_done(cluster, aid)
    assert sorted(r["ArrayTaskId"] for r in recs) == ["0", "1", "2"]
    assert all(state(r) == "COMPLETED" for r in recs), recs
    (m,) = wait_done(cluster, mid)
    mlog = read(d / f"hpcepm-hpcepm-merge-{mid}.out")
    assert state(m) == "COMPLETED", f"{m}\n{mlog}"
    out = output_of(d)
    for i in range(3):
        assert shard_output(out, i, 3).is_file()
        assert f"shard {i}/3 of job.yaml" in read(d / f"hpcepm-hpcepm-shard-{aid}_{i}.out")
    assert "12/12 task(s) done from 3 shard file(s)" in mlog, mlog
    assert_same_results(out, smoke_ref)
    assert "report in report/" in mlog and (d / "report" / "report.md").is_file(), mlog


@cluster_test
def test_time_limit_signal_checkpoint_requeue_complete(cluster, long_ref, tmp_path):
    """--time=1 with --signal=B:USR1@55: the first time-limit test after the start signals the script,
    the campaign checkpoints (exit 3), the script requeues itself, and the requeued runs finish from the
    checkpoints; the file then equals an uninterrupted run."""
    d = job_dir(tmp_path, "tlimit", LONG_JOB)
    script = user_copy("campaign.sbatch", tmp_path / "scripts")
    # Submit so that the job starts ~8 s before slurmctld's next time-limit test: the signal then comes
    # a few seconds into the campaign, in the middle of a task.
    target = cluster.next_time_limit_check() - 9.0
    if target < time.time():
        target += 30.0
    time.sleep(max(0.0, target - time.time()))
    jid = submit(
        cluster,
        script,
        ["job.yaml"],
        d,
        ["--ntasks=2", "--cpus-per-task=1", "--time=1", "--signal=B:USR1@55"],
    )
    (rec,) = wait_done(cluster, jid, timeout=240)
    log = read(d / f"hpcepm-hpcepm-{jid}.out")
    assert state(rec) == "COMPLETED" and rec["ExitCode"] == "0:0", f"{rec}\n{log}"
    assert int(rec["Restarts"]) >= 1, f"never requeued:\n{log}"
    assert "SIGUSR1 received: checkpointing" in log, log
    assert f"hpcepm-campaign exited with {EXIT_INTERRUPTED}" in log, log
    assert "requeueing job" in log, log
    assert re.search(r"stopped D2_L128_\S+ at gamma=\S+, checkpoint saved", log), log
    assert re.search(r"resuming D2_L128_\S+ from its checkpoint", log), log
    assert log.rstrip().splitlines()[-1].endswith("hpcepm-campaign exited with 0"), log
    out = output_of(d)
    assert not list(ckpt_dir(out).glob("*.npz")), "checkpoints left behind"
    assert_same_results(out, long_ref())


@cluster_test
def test_scancelled_shard_rerun_alone_then_merge(cluster, long_ref, tmp_path):
    d = job_dir(tmp_path, "cancel", LONG_JOB)
    arr = user_copy("array.sbatch", tmp_path / "scripts")
    mrg = user_copy("merge.sbatch", tmp_path / "scripts")
    aid = submit(cluster, arr, ["job.yaml", "3"], d, ["--array=0-2", "--cpus-per-task=1"])
    mid = submit(
        cluster, mrg, ["job.yaml", "3"], d, [f"--dependency=afterok:{aid}"], env={"HPCEPM_ANALYZE": "0"}
    )
    log1 = d / f"hpcepm-hpcepm-shard-{aid}_1.out"
    # cancel shard 1 in its first task: as soon as the file counts its first attempt (its stop handlers
    # are installed by then), not a fixed time after, which a fast machine could spend finishing the task
    wait_for(lambda: task_started(shard_output(output_of(d), 1, 3)), 120, "shard 1 to start a task",
             poll=0.05)
    cluster.run(["scancel", f"{aid}_1"])
    recs = {r["ArrayTaskId"]: r for r in wait_done(cluster, aid, timeout=180)}
    assert state(recs["1"]) == "CANCELLED", recs["1"]
    assert state(recs["0"]) == "COMPLETED" and state(recs["2"]) == "COMPLETED", recs
    assert "SIGTERM received" in read(log1), read(log1)
    assert re.search(r"stopped D2_L128_\S+ at gamma=\S+, checkpoint saved", read(log1)), read(log1)
    out = output_of(d)
    with h5py.File(shard_output(out, 1, 3), "r") as f:
        assert not np.all(f["tasks/status"][:] == 1), "shard 1 finished before it was cancelled"

    def never_satisfied():
        (m,) = cluster.jobs(mid)
        return m if m.get("Reason") == "DependencyNeverSatisfied" else None

    m = wait_for(never_satisfied, 30, "the merge job's dependency to fail")
    assert state(m) == "PENDING"
    cluster.run(["scancel", mid])

    rid = submit(cluster, arr, ["job.yaml", "3"], d, ["--array=1", "--cpus-per-task=1"])
    mid2 = submit(
        cluster, mrg, ["job.yaml", "3"], d, [f"--dependency=afterok:{rid}"], env={"HPCEPM_ANALYZE": "0"}
    )
    (r,) = wait_done(cluster, rid, timeout=180)
    rlog = read(d / f"hpcepm-hpcepm-shard-{rid}_1.out")
    assert state(r) == "COMPLETED", f"{r}\n{rlog}"
    assert re.search(r"resuming D2_L128_\S+ from its checkpoint", rlog), rlog
    (m2,) = wait_done(cluster, mid2)
    mlog = read(d / f"hpcepm-hpcepm-merge-{mid2}.out")
    assert state(m2) == "COMPLETED", f"{m2}\n{mlog}"
    assert "6/6 task(s) done from 3 shard file(s)" in mlog, mlog
    assert_same_results(out, long_ref())


@cluster_test
def test_cluster_stop_cancels_jobs_and_daemons(tmp_path):
    """The harness itself: a job left running is killed and every daemon is gone after stop()."""
    reason = ensure_installed()
    if reason is not None:
        pytest.skip(f"SLURM not available: {reason}")
    c = SlurmCluster(tmp_path / "c")
    c.start()
    try:
        pid_file = tmp_path / "job.pid"
        script = tmp_path / "sleep.sh"
        script.write_text(f"#!/bin/bash\nsleep 300 &\necho $! > {pid_file}\nwait\n")
        jid = c.sbatch(["-o", str(tmp_path / "sleep.out"), str(script)])
        c.wait_state(jid, {"RUNNING"}, timeout=30)
        job_pid = int(wait_for(lambda: read(pid_file).strip(), 30, "the job's pid file"))
        pids = [p.pid for p in c.procs.values()] + [c.munged_pid, job_pid]
        assert job_pid in c.leftover_processes()
    finally:
        c.stop()
    # stop() returns once it has signalled and reaped its own daemons; the job's sleep is init's to reap
    wait_for(lambda: all(pid_gone(p) for p in pids), 30, f"processes {pids} to be gone", poll=0.05)
    assert c.leftover_processes() == []
    with pytest.raises(SlurmError, match="already holds a cluster"):
        SlurmCluster(tmp_path / "c").start()


@pytest.mark.parametrize("name", ["campaign.sbatch", "array.sbatch", "merge.sbatch"])
def test_scripts_parse_and_keep_directives_before_commands(name):
    """bash -n passes; sbatch reads #SBATCH lines only above the first command, so every directive
    (the EDIT 1 line included) must come before it; exactly one EDIT 1 and one EDIT 2 line."""
    path = SLURM_DIR / name
    p = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    lines = path.read_text().splitlines()
    first_cmd = next(i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#"))
    directives = [i for i, ln in enumerate(lines) if ln.startswith("#SBATCH")]
    assert directives and max(directives) < first_cmd
    assert sum("# EDIT 1" in ln for ln in lines) == 1 and sum("# EDIT 2" in ln for ln in lines) == 1
    assert "--partition=CHANGE_ME" in lines[[i for i, ln in enumerate(lines) if "# EDIT 1" in ln][0]]
    assert lines[[i for i, ln in enumerate(lines) if "# EDIT 2" in ln][0]].startswith("hpcepm_env() {")


@pytest.mark.parametrize("name", ["campaign.sbatch", "array.sbatch", "merge.sbatch"])
def test_scripts_import_only_what_hpcepm_has(name):
    """Every `from hpcepm... import ...` the scripts run (inline Python) imports: a renamed module or
    function must break here, not on a cluster after the shards ran."""
    text = (SLURM_DIR / name).read_text()
    imports = sorted({m.group(0) for m in re.finditer(r"from hpcepm[\w.]* import [\w, ]+", text)})
    if "import" in text.replace("# ", ""):  # inline Python: the pattern must see its imports
        assert imports, f"{name}: no hpcepm import found (the pattern is stale)"
    if not imports:
        return
    p = subprocess.run([sys.executable, "-c", "; ".join(imports)], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
