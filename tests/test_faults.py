"""Storage faults on real file systems: a full disk (tmpfs filled to the last byte, a hole punched into the
result file), a file system that turns read-only mid-run (ext4 image, kernel error), read-only and
unwritable outputs, a truncated shard; and the limits and the pre-flight that refuse a job that cannot run.

Every fault asserts the exit code (4 for a storage fault, 2 for a refusal), the time to exit, the one
message line (file, operation, errno; no traceback), that every done row is intact, that no temporary is
left, and that the rerun once space returns is bitwise identical to an uninterrupted run. Mounting needs
root: without it the fault tests skip with the reason (fault_helpers.mount_refusal).

Size: ~580 lines, over the ~400 of a module: one test per fault of the list and the conventions of the
limits and of the layout they rely on, sharing the reference runs (module fixtures).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import fault_helpers as fh
import h5py
import mpi_helpers as mh
import numpy as np
import pytest

from hpcepm.cli.common import EXIT_OK, EXIT_STORAGE, EXIT_USAGE
from hpcepm.job import limits, parse_job
from hpcepm.results import hdf5 as st
from hpcepm.results import layout, sidecar

REFUSAL = fh.mount_refusal()
needs_mount = pytest.mark.skipif(REFUSAL is not None, reason=str(REFUSAL))
needs_mpirun = pytest.mark.skipif(not mh.have_mpirun(), reason="mpirun not installed")
SMOKE = (mh.REPO / "jobs" / "smoke.yaml").read_text()
# One task of ~3 s (L = 256) and three tiny ones: a signal or a periodic checkpoint lands mid-task.
BIG = """name: big
seed: 7
gamma_max: 1.0
dgamma: 0.01
output: {output}
ensembles:
  - dim: 2
    L: [8, 256]
    R: [0.3]
    samples: {samples}
"""
LIMIT_S = 30.0  # every fault ends the run within this


def run_order(job_path: Path) -> list[str]:
    """Task keys in the order the campaign runs them (largest predicted first, ties in job order)."""
    from hpcepm.campaign import setup
    from hpcepm.campaign.scheduler import todo_order
    from hpcepm.cli.campaign import predicted_seconds

    tasks = setup.prepare(str(job_path), None, 0.0, 1, check_space=False).tasks
    return [tasks[i].key_str for i in todo_order(tasks, [False] * len(tasks), predicted_seconds(tasks))]


def job(d: Path, output: Path, text: str = SMOKE, **repl: str) -> Path:
    text = re.sub(r"^output: .*$", f"output: {output}", text, flags=re.M)
    for old, new in repl.items():
        text = text.replace(old, new)
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"job-{abs(hash(text)) % 10**8}.yaml"
    p.write_text(text)
    return p


def run(n, job_path: Path, *args: str, timeout: float = 180) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    r = mh.run_campaign(n, str(job_path), *args, timeout=timeout)
    return r, time.monotonic() - t0


def reference(d: Path, text: str = SMOKE, **repl: str) -> Path:
    out = d / "ref.h5"
    r, _ = run(None, job(d, out, text, **repl))
    assert r.returncode == 0, r.stderr
    return out


def precreate(job_path: Path) -> Path:
    """The job's result file as the campaign creates it, before any task (so that a test can fill the
    disk after creation and before the first row)."""
    from hpcepm.campaign import setup

    plan = setup.prepare(str(job_path), None, 0.0, 1, check_space=False)
    st.open_store(plan.output, plan.info, plan.tasks).close(stamp=False)
    st.lock_output(plan.output).close()  # the lock file's block is taken before the disk is filled
    return plan.output


OLD_STAMP = b"2000-01-01T00:00:00Z"


def _age_updated(path: Path) -> int:
    """Set the file's `updated` stamp (S20, one-second resolution) to OLD_STAMP in place, so that the next
    run's stamp is later without waiting a second; its byte offset."""
    from hpcepm.results.rows import find_updated

    with h5py.File(path, "r") as f:
        at = find_updated(f, path)
    assert at is not None, path
    fd = os.open(path, os.O_WRONLY)
    try:
        assert os.pwrite(fd, OLD_STAMP, at) == len(OLD_STAMP)
    finally:
        os.close(fd)
    return at


def assert_one_fault(log: str, pattern: str) -> None:
    lines = fh.fault_lines(log)
    assert len(lines) == 1, log
    assert re.search(pattern, lines[0]), lines[0]
    assert "Traceback" not in log, log


@pytest.fixture(scope="module")
def smoke_ref(tmp_path_factory) -> Path:
    return reference(tmp_path_factory.mktemp("smoke_ref"))


@pytest.fixture(scope="module")
def big_ref(tmp_path_factory) -> Path:
    return reference(tmp_path_factory.mktemp("big_ref"), BIG.replace("{samples}", "2"))


FINE = {"dgamma: 0.02 ": "dgamma: 0.0005 "}  # 1201 strains: a row of obs/sigma spans whole pages


@pytest.fixture(scope="module")
def fine_ref(tmp_path_factory) -> Path:
    return reference(tmp_path_factory.mktemp("fine_ref"), **FINE)


# ------------------------------------------------------------------------------------------ creation


@needs_mount
@pytest.mark.parametrize("n", [None, 2, 3], ids=["serial", "n2", "n3"])
def test_full_at_creation(tmp_path, smoke_ref, n):
    """40 KiB tmpfs: the pre-flight refuses (exit 2, the numbers, nothing created); past it
    (--skip-space-check) the creation fails cleanly (exit 4, one line, nothing but the lock left); with
    space back the rerun equals the reference."""
    if n is not None and not mh.have_mpirun():
        pytest.skip("mpirun not installed")
    with fh.tmpfs(tmp_path / "m", "40k") as m:
        j = job(tmp_path, m / "smoke.h5")
        r, took = run(n, j)
        assert r.returncode == EXIT_USAGE and took < LIMIT_S, r.stderr
        assert re.search(r"not enough room on the file system of .*: this run needs about [\d.]+ KiB "
                         r"\(result file [\d.]+ KiB.*\) and \d+ inodes, it has 40 KiB", r.stderr), r.stderr
        assert r.stderr.count("hpcepm-campaign: error:") == 1 and not list(m.iterdir())
        r, took = run(n, j, "--skip-space-check")
        assert r.returncode == EXIT_STORAGE and took < LIMIT_S, r.stderr
        assert_one_fault(r.stderr, r"storage fault: reserve space for .*smoke\.h5\.tmp-create \(new result "
                                   r"file\): \[Errno 28\] No space left on device; nothing was changed")
        assert sorted(p.name for p in m.iterdir()) == ["smoke.h5.lock"]
        if n is None:  # the traceback is in the debug log only
            r, _ = run(n, j, "--skip-space-check", "--debug")
            assert r.returncode == EXIT_STORAGE and "DEBUG storage fault before the first task" in r.stderr
            assert "Traceback" in r.stderr and "OSError: [Errno 28]" in r.stderr, r.stderr
        fh.resize(m, "4m")
        r, _ = run(n, j)
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(m / "smoke.h5", smoke_ref)
        assert not fh.temporaries(m)


# ------------------------------------------------------------------------------------------ rows


@needs_mount
def test_rows_need_no_space(tmp_path, smoke_ref):
    """A disk full after creation does not stop the rows: they overwrite bytes allocated at creation, and
    the file never grows (size unchanged, `updated` rewritten in place)."""
    n = None
    with fh.tmpfs(tmp_path / "m", "1m") as m:
        out = precreate(job(tmp_path, m / "smoke.h5"))
        size = out.stat().st_size
        _age_updated(out)
        with h5py.File(out, "r") as f:
            created = f.attrs["updated"]
        fh.fill(m)
        r, _ = run(n, job(tmp_path, m / "smoke.h5"), "--skip-space-check")
        assert r.returncode == EXIT_OK, r.stderr
        assert out.stat().st_size == size and fh.free_bytes(m) == 0
        with h5py.File(out, "r") as f:
            assert f.attrs["updated"] > created and f.attrs["updated"].dtype == np.dtype("S20")
        fh.assert_same(out, smoke_ref)


@needs_mount
@pytest.mark.parametrize("n", [None, 2], ids=["serial", "n2"])
def test_row_write_fault_keeps_done_rows(tmp_path, fine_ref, n):
    """A row write that needs space (a hole punched in the last task's curve, the disk full): exit 4 with
    the row's file, operation and errno; the 11 rows done are intact; the rerun equals the reference."""
    if n is not None and not mh.have_mpirun():
        pytest.skip("mpirun not installed")
    ref = fine_ref
    with fh.tmpfs(tmp_path / "m", "2m") as m:
        j = job(tmp_path, m / "smoke.h5", **FINE)
        out = precreate(j)
        last_key = run_order(j)[-1]  # largest predicted first: the last to run
        last = fh.keys(out).index(last_key)
        fh.punch_hole(out, "obs/sigma", last)
        filler = fh.fill(m)
        r, took = run(n, j, "--skip-space-check")
        assert r.returncode == EXIT_STORAGE and took < LIMIT_S, r.stderr
        assert_one_fault(r.stderr, r"storage fault( on rank 1)?: write .*smoke\.h5 "
                                   rf"\(row of {re.escape(last_key)}\): \[Errno 28\] No space left on device")
        assert fh.assert_done_rows_intact(out, ref) == 11
        filler.unlink()
        r, _ = run(n, j)
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(out, ref)
        assert not fh.temporaries(m)


@needs_mount
def test_full_during_avalanche_lists(tmp_path):
    """Room for two avalanche lists only: exit 4 naming the list, two rows done and intact, no temporary;
    the rerun equals the reference, lists included."""
    aval = {"threads: 1": "threads: 1\navalanches: true"}
    ref = reference(tmp_path / "ref", **aval)
    with fh.tmpfs(tmp_path / "m", "1m") as m:
        j = job(tmp_path, m / "smoke.h5", **aval)
        out = precreate(j)
        filler = fh.fill(m, leave=2 * os.statvfs(m).f_frsize)
        r, took = run(None, j, "--skip-space-check")
        assert r.returncode == EXIT_STORAGE and took < LIMIT_S, r.stderr
        assert_one_fault(r.stderr, r"write .*smoke\.h5\.avalanches/D2_L\d+_R[\d.]+_s\d\.npy \(avalanche list "
                                   r"of D2_L\d+_R[\d.]+_s\d\): \[Errno 28\]")
        assert fh.assert_done_rows_intact(out, ref) == 2 and not fh.temporaries(m)
        filler.unlink()
        r, _ = run(None, j)
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(out, ref)
        for p in st.avalanche_dir(ref).iterdir():
            assert (st.avalanche_dir(out) / p.name).read_bytes() == p.read_bytes()


# ------------------------------------------------------------------------------------------ checkpoints


@needs_mount
@needs_mpirun
@pytest.mark.parametrize("how", ["SIGTERM-ranks-n2", "SIGUSR1-serial"])
def test_full_during_checkpoint_on_signal(tmp_path, big_ref, how):
    """Disk full, then a stop signal mid-task: the checkpoint cannot be written: exit 4 (not 3) within
    30 s naming the checkpoint, no temporary left, done rows intact; the rerun equals the reference.
    Mid-task by construction: the task's process stops itself (tests/fault_inject.py) right after its
    first row write (the largest task, D2_L256_R0.3_s0, runs first), is signalled, then continued."""
    n = 2 if how.endswith("n2") else None
    marker = tmp_path / "stopped"
    with fh.tmpfs(tmp_path / "m", "4m") as m:
        j = job(tmp_path, m / "big.h5", BIG, **{"{samples}": "2"})
        out = precreate(j)
        filler = fh.fill(m)
        rule = {"call": "pwrite", "path": r"/big\.h5$", "times": 1, "do": "stop", "marker": str(marker),
                "rank": 1 if n else 0}
        proc = mh.start_injected(n, str(j), "--skip-space-check", "--checkpoint-every", "0",
                                 log=tmp_path / "run.log", rules=[rule])
        t0 = time.monotonic()  # a hang guard only: the process gets there
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() - t0 < 300, (tmp_path / "run.log").read_text()
            time.sleep(0.02)
        with h5py.File(out, "r", locking=False) as f:
            row = fh.keys(out).index("D2_L256_R0.3_s0")
            assert f["tasks/attempts"][row] == 1 and f["tasks/status"][row] == 0
        t0 = time.monotonic()
        targets = mh.rank_pids(proc) if n else [proc.pid]
        for pid in targets:
            os.kill(pid, signal.SIGTERM if how.startswith("SIGTERM") else signal.SIGUSR1)
        os.kill(int(marker.read_text()), signal.SIGCONT)
        rc = mh.wait_gone(proc, timeout=60)
        took, log = time.monotonic() - t0, (tmp_path / "run.log").read_text()
        assert rc == EXIT_STORAGE and took < LIMIT_S, log
        assert_one_fault(log, r"write .*big\.h5\.ckpt/D2_L256_R0\.3_s0\.npz "
                              r"\(checkpoint of D2_L256_R0\.3_s0\): \[Errno 28\]")
        assert not fh.temporaries(m)
        fh.assert_done_rows_intact(out, big_ref)
        filler.unlink()
        r, _ = run(n, j)
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(out, big_ref)


@needs_mount
def test_full_during_periodic_checkpoint(tmp_path, big_ref):
    """Disk full while a task runs with --checkpoint-every 0.3: the periodic save fails: exit 4 within
    30 s; the rerun equals the reference."""
    with fh.tmpfs(tmp_path / "m", "4m") as m:
        j = job(tmp_path, m / "big.h5", BIG, **{"{samples}": "2"})
        out = precreate(j)
        filler = fh.fill(m)
        r, took = run(None, j, "--skip-space-check", "--checkpoint-every", "0.3")
        assert r.returncode == EXIT_STORAGE and took < LIMIT_S, r.stderr
        assert_one_fault(r.stderr, r"write .*big\.h5\.ckpt/D2_L256_R0\.3_s\d\.npz "
                                   r"\(checkpoint of D2_L256_R0\.3_s\d\): \[Errno 28\]")
        assert not fh.temporaries(m) and fh.assert_done_rows_intact(out, big_ref) == 0
        filler.unlink()
        r, _ = run(None, j)
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(out, big_ref)


# ------------------------------------------------------------------------------------------ merge


@needs_mount
def test_full_during_merge(tmp_path, smoke_ref):
    """hpcepm-merge onto a full disk: exit 4, one line, no OUT and no temporary; with space back the merge
    equals the unsharded run. A truncated shard is refused (exit 2) with its sizes."""
    shards = []
    for i in range(2):
        r, _ = run(None, job(tmp_path, tmp_path / "smoke.h5"), "--shard", f"{i}/2")
        assert r.returncode == EXIT_OK, r.stderr
        shards.append(str(tmp_path / f"smoke.shard{i}of2.h5"))
    merge = [sys.executable, "-m", "hpcepm.cli.merge"]
    with fh.tmpfs(tmp_path / "m", "40k") as m:
        t0 = time.monotonic()
        r = subprocess.run([*merge, str(m / "all.h5"), *shards], capture_output=True, text=True, timeout=120,
                           env=mh.env())
        assert r.returncode == EXIT_STORAGE and time.monotonic() - t0 < LIMIT_S, r.stderr
        assert_one_fault(r.stderr, r"hpcepm-merge: storage fault: reserve space for .*\.all\.h5\.merge-\S+ "
                                   r"\(merged result file\): \[Errno 28\] .*; .*all\.h5 was not written")
        assert not list(m.iterdir())
        fh.resize(m, "4m")
        r = subprocess.run([*merge, str(m / "all.h5"), *shards], capture_output=True, text=True, timeout=120,
                           env=mh.env())
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(m / "all.h5", smoke_ref)
    cut = tmp_path / "cut.shard1of2.h5"
    data = Path(shards[1]).read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    r = subprocess.run([*merge, str(tmp_path / "x.h5"), shards[0], str(cut)], capture_output=True, text=True,
                       timeout=120, env=mh.env())
    assert r.returncode == EXIT_USAGE, r.stderr
    assert re.search(rf"shard .*cut\.shard1of2\.h5: truncated: the file has {len(data) // 2:,} bytes, its "
                     rf"header says {len(data):,}", r.stderr), r.stderr


# ------------------------------------------------------------------------------------ read-only, permissions


def _ext4(tmp_path: Path) -> tuple[Path, Path, str]:
    for tool in ("mkfs.ext4", "losetup", "findmnt"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed")
    img, mnt = tmp_path / "ext4.img", tmp_path / "e4"
    subprocess.run(["truncate", "-s", "16M", str(img)], check=True)
    subprocess.run(["mkfs.ext4", "-q", "-F", str(img)], check=True, capture_output=True)
    mnt.mkdir()
    r = subprocess.run(["mount", "-o", "loop,errors=remount-ro", str(img), str(mnt)], capture_output=True,
                       text=True)
    if r.returncode:
        pytest.skip(f"cannot mount an ext4 image: {r.stderr.strip()}")
    dev = Path(subprocess.run(["findmnt", "-n", "-o", "SOURCE", str(mnt)], capture_output=True, text=True,
                              check=True).stdout.strip()).name
    trigger = Path(f"/sys/fs/ext4/{dev}/trigger_fs_error")
    if not dev.startswith("loop") or not trigger.exists():
        fh.umount(mnt)
        pytest.skip(f"no error trigger for {dev}")
    return img, mnt, dev


@needs_mount
@needs_mpirun
def test_read_only_mid_run(tmp_path):
    """The kernel turns the output's ext4 read-only mid-run (errors=remount-ro) under mpirun -n 3: exit 4
    within 30 s with [Errno 30], no crash, every rank stops, done rows intact; remounted, the rerun equals
    the reference."""
    n = 3
    text = SMOKE.replace("L: [8, 12]", "L: [64, 96]").replace("gamma_max: 0.6", "gamma_max: 1.0")
    ref = reference(tmp_path / "ref", text)
    img, mnt, dev = _ext4(tmp_path)
    try:
        j = job(tmp_path, mnt / "ro.h5", text)
        proc = mh.start_campaign(n, str(j), log=tmp_path / "run.log")
        t0 = time.monotonic()
        while fh.done_count(mnt / "ro.h5") < 2 and time.monotonic() - t0 < 60:
            assert proc.poll() is None, (tmp_path / "run.log").read_text()
            time.sleep(0.02)
        t0 = time.monotonic()
        Path(f"/sys/fs/ext4/{dev}/trigger_fs_error").write_text("1")
        rc = mh.wait_gone(proc, timeout=60)
        took, log = time.monotonic() - t0, (tmp_path / "run.log").read_text()
        assert rc == EXIT_STORAGE and took < LIMIT_S, log
        # the first rank to touch the file after the remount reports it: a row write through its open
        # descriptor, or the open of a rank that had none open (which, depends on the timing)
        assert_one_fault(log, r"(write|open for writing) .*ro\.h5.*: \[Errno 30\] Read-only file system")
        assert fh.assert_done_rows_intact(mnt / "ro.h5", ref) >= 2
    finally:
        fh.umount(mnt)
    subprocess.run(["mount", "-o", "loop", str(img), str(mnt)], check=True)
    try:
        r, _ = run(n, j)
        assert r.returncode == EXIT_OK, r.stderr
        fh.assert_same(mnt / "ro.h5", ref)
        assert not fh.temporaries(mnt)
    finally:
        fh.umount(mnt)


@needs_mount
def test_unwritable_outputs_are_refused(tmp_path, smoke_ref):
    """Exit 2 with one line, nothing written: a read-only file system, an output below a regular file, a
    result file this user may not write (root without CAP_DAC_OVERRIDE, setpriv)."""
    with fh.tmpfs(tmp_path / "ro", "1m", "ro") as ro:
        r, _ = run(None, job(tmp_path, ro / "out.h5"))
        assert r.returncode == EXIT_USAGE and "the file system of" in r.stderr and "is read-only" in r.stderr
        assert not list(ro.iterdir())
    (tmp_path / "plain").write_text("x")
    r, _ = run(None, job(tmp_path, tmp_path / "plain" / "sub" / "out.h5"))
    assert r.returncode == EXIT_USAGE and re.search(r"plain is a regular file, not a directory", r.stderr)
    assert (tmp_path / "plain").read_text() == "x"
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv not installed (needed to drop root's permission override)")
    other = tmp_path / "other"
    other.mkdir()
    shutil.copyfile(smoke_ref, other / "out.h5")
    os.chown(other / "out.h5", 1000, 1000)
    os.chmod(other / "out.h5", 0o644)
    before = (other / "out.h5").read_bytes()
    drop = ["setpriv", "--inh-caps=-dac_override,-dac_read_search",
            "--bounding-set=-dac_override,-dac_read_search"]
    cmd = [*drop, *mh.campaign_cmd(None, str(job(other, other / "out.h5")))]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=mh.env(), cwd=mh.REPO)
    assert r.returncode == EXIT_USAGE, r.stderr
    assert "permission denied: this user may not read and write it (owner uid 1000, mode 0644)" in r.stderr
    assert (other / "out.h5").read_bytes() == before


@pytest.mark.skipif(not os.environ.get("HPCEPM_NOFLOCK_DIR"),
                    reason="set HPCEPM_NOFLOCK_DIR to a folder on a file system without flock (NFS without "
                           "a lock manager, Lustre mounted noflock): the local file systems a test can mount "
                           "here (tmpfs, ext4) all support flock")
def test_no_flock_warns_and_runs(tmp_path, smoke_ref):
    d = Path(os.environ["HPCEPM_NOFLOCK_DIR"]) / f"hpcepm-noflock-{os.getpid()}"
    d.mkdir()
    try:
        r, _ = run(None, job(tmp_path, d / "out.h5"))
        assert r.returncode == EXIT_OK, r.stderr
        assert "has no flock" in r.stderr and "running without the lock" in r.stderr
        fh.assert_same(d / "out.h5", smoke_ref)
    finally:
        shutil.rmtree(d)


def test_stale_temporaries_are_removed_by_the_next_run(tmp_path, smoke_ref):
    """Temporaries of killed writers (creation, checkpoint, avalanche list) are removed by the next run."""
    out = tmp_path / "out.h5"
    j = job(tmp_path, out)
    for p in (tmp_path / "out.h5.tmp-create", tmp_path / "out.h5.ckpt" / ".D2_L8_R0.3_s0.npz.abc123.tmp",
              tmp_path / "out.h5.avalanches" / ".D2_L8_R0.3_s0.npy.x1y2.tmp"):
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"partial")
    r, _ = run(None, j)
    assert r.returncode == EXIT_OK and r.stderr.count("left by an interrupted run") == 3, r.stderr
    assert not fh.temporaries(tmp_path) and not (tmp_path / "out.h5.ckpt").exists()
    fh.assert_same(out, smoke_ref)


# ------------------------------------------------------------------------------------- limits, pre-flight


def _job(text: str, tmp_path: Path):
    return parse_job(text, tmp_path)


def test_task_limit_convention(tmp_path):
    """A job of more than MAX_TASKS tasks is refused from its counts (no task list built): 1e12 samples in
    well under a second, exit 2 naming the ensemble."""
    huge = SMOKE.replace("samples: 2", "samples: 1000000000000")
    t0 = time.monotonic()
    with pytest.raises(ValueError, match=r"ensembles\[0\]\.samples: the job has 6,000,000,000,000 tasks "
                                         r".* more than the 1,000,000 a job may have"):
        limits.check_task_count(_job(huge, tmp_path))
    assert time.monotonic() - t0 < 1.0
    assert limits.check_task_count(_job(SMOKE, tmp_path)) == 12
    r, took = run(None, job(tmp_path, tmp_path / "huge.h5", huge))
    assert r.returncode == EXIT_USAGE and took < LIMIT_S and "more than the 1,000,000" in r.stderr
    assert not (tmp_path / "huge.h5").exists() and not (tmp_path / "huge.h5.lock").exists()


def test_task_count_convention(tmp_path):
    """task_counts: per (D, L), (R or M values) x samples[L]; a shard i/n holds at most ceil(count / n)."""
    j = _job(SMOKE.replace("samples: 2", "samples: {8: 5, 12: 2}"), tmp_path)
    assert limits.task_counts(j) == {(2, 8): 15, (2, 12): 6} and j.n_tasks == 21
    assert limits.task_counts(j, (0, 4)) == {(2, 8): 4, (2, 12): 2}
    assert layout.counts_of(j.tasks()) == limits.task_counts(j)


def test_workers_memory_convention(tmp_path):
    """workers x memory_per_worker(largest lattice) <= physical memory, else JobError with the numbers."""
    from hpcepm.job.jobfile import memory_per_worker

    j = _job(SMOKE, tmp_path)
    need = memory_per_worker(j.params(2, 12, 0.3))
    limits.check_workers_memory(j, 4, available=4 * need)
    with pytest.raises(ValueError, match=r"5 workers on this machine each need about .* for L=12 in 2D"):
        limits.check_workers_memory(j, 5, available=4 * need)
    assert limits.local_workers(1) == 1


@pytest.mark.parametrize("dim,L,precision,snaps,aval", [
    (2, 16, "float64", (), False), (2, 64, "float32", (0.05, 0.1), True), (2, 256, "float64", (0.1,), False),
    (3, 16, "float32", (0.05,), False), (3, 24, "float64", (0.05, 0.1), True), (3, 48, "float64", (), False),
])
def test_checkpoint_size_convention(tmp_path, dim, L, precision, snaps, aval):
    """sidecar.checkpoint_bytes (the saved state, array by array, + 400 B per npz entry) bounds the real
    checkpoint file, within 10 % + 64 KiB (+ the records' bound): 2D and 3D, float64 and float32,
    snapshots, avalanches, the lazy path (3D L = 48: its lazy_* entries)."""
    from hpcepm.model.engine import Simulation
    from hpcepm.model.memory import avalanche_bound
    from hpcepm.model.sample import SampleParams

    p = SampleParams(dim=dim, L=L, R=0.3, gamma_max=1.0, dgamma=0.01, precision=precision, snapshots=snaps,
                     avalanches=aval)
    sim = Simulation(p, np.random.SeedSequence(1))
    sim.advance(0.15)
    path = st.save_checkpoint(tmp_path / "o.h5", (dim, L, 0.3, float("nan"), 0), sim.save_state(), "h")
    real = path.stat().st_size
    est = sidecar.checkpoint_bytes(p)
    records = 40 * avalanche_bound(p.N, p.gamma_max) if aval else 0  # the bound at the end of the run
    assert real <= est <= 1.1 * real + 64 * 1024 + records, (real, est)


def test_avalanche_list_convention(tmp_path):
    """avalanche_bytes (128 + 40 x model.memory.avalanche_bound(N, gamma_max)) bounds the real lists; 0
    when not kept."""
    from hpcepm.model.engine import run as run_engine
    from hpcepm.model.sample import SampleParams

    for dim, L in ((2, 4), (2, 8), (2, 32), (3, 8)):
        p = SampleParams(dim=dim, L=L, R=0.3, gamma_max=2.0, dgamma=0.01, avalanches=True)
        path = st.save_avalanches(tmp_path / "o.h5", (dim, L, 0.3, float("nan"), 0),
                                  run_engine(p, np.random.SeedSequence(2)).avalanches)
        assert path.stat().st_size <= sidecar.avalanche_bytes(p), (dim, L)
    assert sidecar.avalanche_bytes(SampleParams(dim=2, L=8, R=0.3)) == 0


def test_file_blocks_convention():
    """Files beside the result file count whole 4 KiB blocks (an empty one too)."""
    assert [limits.blocks(n) for n in (0, 1, 4096, 4097)] == [4096, 4096, 4096, 8192]


@pytest.mark.parametrize("body", [SMOKE, SMOKE.replace("samples: 2", "samples: 700"),
                                  SMOKE.replace("threads: 1", "threads: 1\nsnapshots: [0.2, 0.4]"),
                                  BIG.replace("{samples}", "3000")],
                         ids=["smoke", "many", "snapshots", "big"])
def test_file_size_estimate(tmp_path, body):
    """layout.file_bytes from the counts alone is within [real, 1.05 real + 64 KiB] of the created file."""
    from hpcepm.campaign import preflight

    path = job(tmp_path, tmp_path / "out.h5", body)
    j = parse_job(path.read_text(), tmp_path)
    est = preflight.file_bytes(j, limits.task_counts(j))
    real = precreate(path).stat().st_size
    assert real <= est <= 1.05 * real + 64 * 1024, (real, est)


# ------------------------------------------------------------------------------------- the file never grows


def test_row_offset_convention(tmp_path, smoke_ref):
    """offset(d, row) = chunk_offset[row // rows_per_chunk] + (row % rows_per_chunk) * row_bytes: the bytes
    there are the row h5py reads, for every dataset and row."""
    from hpcepm.results.rows import read_layout

    with h5py.File(smoke_ref, "r") as f:
        lay = read_layout(f, smoke_ref)
        data = smoke_ref.read_bytes()
        assert set(lay.spans) == {f"{g}/{n}" for g in ("tasks", "obs") for n in f[g]}
        for name, span in lay.spans.items():
            for row in range(f[name].shape[0]):
                want = np.ascontiguousarray(f[name][row]).tobytes()
                at = span.offset(row)
                assert data[at: at + len(want)] == want, (name, row)


def test_updated_is_rewritten_in_place(tmp_path, smoke_ref):
    """A run stamps `updated` (S20) in place: same size, same bytes but those 20, found at the offset the
    object-header reader gives; a file whose `updated` is variable-length (hpcepm 0.1) is rewritten once."""
    from hpcepm.results.rows import find_updated

    out = tmp_path / "out.h5"
    shutil.copyfile(smoke_ref, out)
    at = _age_updated(out)
    before = out.read_bytes()
    assert before[at: at + 20] == OLD_STAMP
    r, _ = run(None, job(tmp_path, out))
    assert r.returncode == EXIT_OK, r.stderr
    after = out.read_bytes()
    assert len(after) == len(before) and after[at: at + 20] > before[at: at + 20]
    assert after[:at] == before[:at] and after[at + 20:] == before[at + 20:]
    old = tmp_path / "old"
    old.mkdir()
    shutil.copyfile(mh.REPO / "tests" / "data" / "v0_1" / "smoke.h5", old / "smoke.h5")
    with h5py.File(old / "smoke.h5", "r") as f:
        assert not layout.updated_is_fixed(f) and find_updated(f, old / "smoke.h5") is None
    r, _ = run(None, job(old, old / "smoke.h5"))
    # Rewritten once: by the fixed-width rewrite, or by the extension that adds columns declared since
    # 0.1 (dn_initial, dsig_initial), which builds the same new layout.
    assert r.returncode == EXIT_OK, r.stderr
    assert "rewriting it once" in r.stderr or "adding column(s)" in r.stderr, r.stderr
    with h5py.File(old / "smoke.h5", "r") as f:
        assert layout.updated_is_fixed(f) and find_updated(f, old / "smoke.h5") is not None
