"""The result file (hpcepm/results/hdf5.py, schema.py, sidecar.py, summary.py; docs/FORMAT.md), serial
mode; the parallel mode is exercised by tests/test_campaign.py under real mpirun."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from hpcepm.job.jobfile import parse_job
from hpcepm.model.sample import AVALANCHE_DTYPE, COUNTERS, Result
from hpcepm.results import hdf5 as st
from hpcepm.results import schema

JOB = """
name: t
variant: standard
seed: 5
gamma_max: 0.1
dgamma: 0.02
output: out.h5
{extra}
ensembles:
  - dim: 2
    L: [8, 12]
    R: {R}
    samples: {samples}
"""


def make_job(tmp_path: Path, R="[0.3, 0.6]", samples=1, extra="", seed=5):
    text = JOB.format(R=R, samples=samples, extra=extra).replace("seed: 5", f"seed: {seed}")
    job = parse_job(text, tmp_path)
    info = st.JobInfo(job.name, job.text, job.model_hash(), job.variant, job.seed)
    return job, info, job.tasks()


def fake_result(K1: int, value: float, snapshots: int = 0, L: int = 8, avalanches: bool = False) -> Result:
    """A Result whose every number is derived from `value` (so a row's completeness can be checked)."""
    return Result(
        gamma=np.arange(K1) * 0.02, sigma=value + np.arange(K1, dtype=float), n=value / 10 + np.zeros(K1),
        dsig_max=value + 0.1, gamma_at_dsig_max=value + 0.2, dn_max=value + 0.3, gamma_at_dn_max=value + 0.4,
        counters={c: int(value) + j for j, c in enumerate(COUNTERS)}, wall_s=1.5, cpu_s=1.25,
        residual_mean_stress=1e-15, residual_line_means=2e-15, fft_switch=7,
        snapshot_gamma=np.zeros(snapshots),
        snapshot_counts=(np.full((snapshots, L, L), int(value), dtype=np.int32) if snapshots else None),
        avalanches=(np.array([(0.01, 3, 2, 0.5, 0.1)], dtype=AVALANCHE_DTYPE) if avalanches else None),
    )


def test_key_str_convention():
    """key_str((dim, L, R, M, sample)) = tasks.key_string: "D2_L16_R0.5_s3", M shown only if not NaN."""
    assert st.key_str((2, 16, 0.5, math.nan, 3)) == "D2_L16_R0.5_s3"
    r = np.float64(0.1) + np.float64(0.2)
    assert st.key_str((2, 16, r, math.nan, 0)) == "D2_L16_R0.30000000000000004_s0"
    assert st.key_str((3, 8, 0.45, 1.25, 1)) == "D3_L8_R0.45_M1.25_s1"


def test_grid_of_convention(tmp_path):
    """grid gamma_k = k * dgamma, k = 0..K, K = round(gamma_max / dgamma)."""
    _, _, tasks = make_job(tmp_path)
    grid, dg = st.grid_of(tasks)
    assert dg == 0.02
    np.testing.assert_array_equal(grid, np.arange(6) * 0.02)
    with pytest.raises(ValueError, match="tasks"):
        st.grid_of([])


def test_create_layout(tmp_path):
    job, info, tasks = make_job(tmp_path)
    path = tmp_path / "out.h5"
    s = st.open_store(path, info, tasks)
    assert s.created and set(s.rows) == {t.key_str for t in tasks}
    s.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]  # no temporary left
    with h5py.File(path, "r") as f:
        a = f.attrs
        assert a["format"] == "hpcepm-results" and a["format_version"] == 1
        assert a["job_hash"] == job.model_hash() and a["job_yaml"] == job.text and a["job_name"] == "t"
        assert a["variant"] == "standard" and a["seed"] == 5 and a["dgamma"] == 0.02
        assert a["gamma_max"] == pytest.approx(0.1)
        for k in ("hpcepm_version", "git_commit", "versions", "created", "updated"):
            assert a[k], k
        assert "numpy" in a["versions"] and "hdf5" in a["versions"]
        assert len(a["created"]) == 20 and a["created"].endswith("Z")
        T = len(tasks)
        for g in ("tasks", "obs"):
            for name, ds in f[g].items():
                assert ds.shape[0] == T, name
                assert ds.attrs["units"] is not None and ds.attrs["long_name"], name
        gam = f["grid/gamma"]
        assert gam.attrs["units"] == "strain" and h5py.h5ds.is_scale(gam.id)
        np.testing.assert_array_equal(gam[:], np.arange(6) * 0.02)
        for name in ("sigma", "n"):
            ds = f["obs"][name]
            assert ds.shape == (T, 6) and ds.dims[1][0] == gam
            assert np.isnan(ds[:]).all()
        assert (f["tasks/status"][:] == st.PENDING).all() and (f["tasks/attempts"][:] == 0).all()
        np.testing.assert_array_equal(f["tasks/L"][:], [t.key[1] for t in tasks])
        np.testing.assert_array_equal(f["tasks/R"][:], [t.key[2] for t in tasks])
        np.testing.assert_array_equal(f["tasks/sample"][:], [t.key[4] for t in tasks])
        assert np.isnan(f["tasks/M"][:]).all()
        np.testing.assert_array_equal(f["tasks/seed_key"][:], [t.seed_key for t in tasks])
        assert f["tasks/seed_key"].shape == (T, 5)
        assert a["threads"] == 1 and "threads" not in f["tasks"]  # job-wide: a root attribute
        assert sorted(f["tasks"]) + sorted(f["obs"]) == sorted(
            c.name for c in schema.columns() if c.group == "tasks") + sorted(
            c.name for c in schema.columns() if c.group == "obs")
        # early allocation: writing a row never allocates (a kill cannot leave half-written metadata)
        dcpl = f["obs/sigma"].id.get_create_plist()
        assert dcpl.get_alloc_time() == h5py.h5d.ALLOC_TIME_EARLY


def test_write_result_status_last(tmp_path, monkeypatch):
    """A row's data reaches the file before its status: when the status is written, the file already holds
    the data (read back by another reader) and still says pending; the status is the row's last write."""
    _, info, tasks = make_job(tmp_path)
    s = st.open_store(tmp_path / "out.h5", info, tasks)
    seen, names = [], []
    real_put = st.ResultStore._put

    def spy(self, name, row, value, what):
        if name == "tasks/status":
            with schema.open_ro(self.path) as f:
                seen.append((int(f["tasks/status"][2]), float(f["obs/sigma"][2, 3]),
                             float(f["obs/dn_max"][2])))
        names.append(name)
        real_put(self, name, row, value, what)

    monkeypatch.setattr(st.ResultStore, "_put", spy)
    s.write_result(tasks[2].key, fake_result(6, 4.0), rank=3, host="nodeA")
    assert seen == [(st.PENDING, 7.0, 4.3)]
    assert names[-1] == "tasks/status" and names.count("tasks/status") == 1 and "obs/sigma" in names
    s.close()
    t = st.read_table(tmp_path / "out.h5")
    assert t["tasks/rank"][2] == 3 and t["tasks/host"][2] == b"nodeA" and t["tasks/fft_switch"][2] == 7
    assert [t[f"tasks/{c}"][2] for c in COUNTERS] == [4 + j for j in range(len(COUNTERS))]  # fake_result's
    assert t["tasks/wall_s"][2] == 1.5 and t["tasks/cpu_s"][2] == 1.25
    assert t["obs/gamma_at_dsig_max"][2] == pytest.approx(4.2)
    assert st.rows_done(tmp_path / "out.h5").tolist() == [2]
    done = st.read_table(tmp_path / "out.h5", done_only=True)
    assert done["obs/sigma"].shape == (1, 6) and done["grid/gamma"].shape == (6,)


def test_shorter_curve_leaves_nan_tail(tmp_path):
    _, info, tasks = make_job(tmp_path)
    s = st.open_store(tmp_path / "out.h5", info, tasks)
    s.write_result(tasks[0].key, fake_result(4, 1.0), rank=0, host="h")
    s.close()
    row = st.read_table(tmp_path / "out.h5")["obs/sigma"][0]
    np.testing.assert_array_equal(row[:4], [1, 2, 3, 4])
    assert np.isnan(row[4:]).all()


def test_reopen_and_extension_keep_old_rows(tmp_path):
    path = tmp_path / "out.h5"
    _, info1, tasks1 = make_job(tmp_path, samples=1)
    s = st.open_store(path, info1, tasks1)
    for r in range(len(tasks1)):
        s.write_result(tasks1[r].key, fake_result(6, 10.0 + r), rank=1, host="h")
    s.close()
    before = st.read_table(path)
    s = st.open_store(path, info1, tasks1)  # same job: nothing to do
    assert not s.created and s.extended == 0 and (s.status == st.DONE).all()
    s.close()
    job2, info2, tasks2 = make_job(tmp_path, R="[0.3, 0.45, 0.6]", samples=2)
    assert info2.model_hash == info1.model_hash
    s = st.open_store(path, info2, tasks2)
    assert s.extended == len(tasks2) - len(tasks1)
    old = {t.key_str for t in tasks1}
    for t in tasks1:  # old keys keep their rows
        assert s.rows[t.key_str] == [u.key_str for u in tasks1].index(t.key_str)
    new_rows = [s.rows[t.key_str] for t in tasks2 if t.key_str not in old]
    assert new_rows == list(range(len(tasks1), len(tasks2)))  # appended in Job.tasks() order
    first_new = next(t for t in tasks2 if t.key_str not in old)
    s.write_result(first_new.key, fake_result(6, 99.0), rank=1, host="h")
    s.close()
    after = st.read_table(path)
    n = len(tasks1)
    for k, v in before.items():
        if k != "grid/gamma":
            assert after[k][:n].tobytes() == v.tobytes(), k
    assert after["tasks/status"][n:].tolist() == [st.DONE] + [st.PENDING] * (len(tasks2) - n - 1)
    with h5py.File(path, "r") as f:
        assert f.attrs["job_yaml"] == job2.text
    assert not (tmp_path / "out.h5.tmp-extend").exists()


def test_refuses_other_model_and_leaves_file_untouched(tmp_path):
    path = tmp_path / "out.h5"
    _, info, tasks = make_job(tmp_path)
    st.open_store(path, info, tasks).close()
    data, mtime = path.read_bytes(), path.stat().st_mtime_ns
    _, info_b, tasks_b = make_job(tmp_path, seed=6)
    with pytest.raises(st.StoreError, match="job_hash"):
        st.open_store(path, info_b, tasks_b)
    with pytest.raises(st.StoreError, match="another model"):
        st.check_compatible(path, info_b, tasks_b)
    assert path.read_bytes() == data and path.stat().st_mtime_ns == mtime


def test_eager_path_file_at_lazy_sizes_is_refused(tmp_path):
    """The convention "engine path" (hpcepm.job.jobfile): a file that an hpcepm before the lazy path wrote
    at 2D L = 1024 (its hash: the model part without engine_path) is refused by the same job text now,
    saying why, the file untouched; and an all-eager file is not extended by a first lazy lattice."""
    from hpcepm.job.hashes import model_sha

    path = tmp_path / "out.h5"
    text = JOB.format(R="[0.3]", samples=1, extra="").replace("L: [8, 12]", "L: [8, 1024]")
    job = parse_job(text, tmp_path)
    eager_model = {k: v for k, v in job.model().items() if k != "engine_path"}
    assert len(eager_model) == len(job.model()) - 1
    old = st.JobInfo(job.name, job.text, model_sha(eager_model), job.variant, job.seed)
    st.open_store(path, old, job.tasks()).close()
    data = path.read_bytes()
    now = st.JobInfo(job.name, job.text, job.model_hash(), job.variant, job.seed)
    with pytest.raises(st.StoreError, match="another model") as info:
        st.open_store(path, now, job.tasks())
    assert "lazy engine path" in str(info.value) and "engine_path" in str(info.value)
    assert path.read_bytes() == data
    small, info_small, tasks_small = make_job(tmp_path / "s")
    (tmp_path / "s").mkdir()
    st.open_store(tmp_path / "s" / "out.h5", info_small, tasks_small).close()
    big = parse_job(text, tmp_path / "s")
    with pytest.raises(st.StoreError, match="engine_path"):
        st.open_store(tmp_path / "s" / "out.h5", st.JobInfo(big.name, big.text, big.model_hash(), big.variant,
                                                            big.seed), big.tasks())
    assert "engine_path" not in small.model()


def test_refuses_foreign_files(tmp_path):
    _, info, tasks = make_job(tmp_path)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(st.StoreError, match="not a readable HDF5"):
        st.open_store(junk, info, tasks)
    assert junk.read_bytes() == b"not hdf5"
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(st.StoreError, match="not an hpcepm-results file"):
        st.open_store(other, info, tasks)
    with pytest.raises(st.StoreError):
        st.summary(other)


def test_stale_temporaries_are_removed(tmp_path):
    _, info, tasks = make_job(tmp_path)
    for suffix in (".tmp-create", ".tmp-extend"):
        (tmp_path / f"out.h5{suffix}").write_bytes(b"half a file")
    st.open_store(tmp_path / "out.h5", info, tasks).close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]


def test_checkpoint_roundtrip(tmp_path):
    out = tmp_path / "out.h5"
    key = (2, 8, 0.3, math.nan, 1)
    state = {"sigma": np.arange(5.0), "gamma": np.array(0.25), "rng": np.array([1, 2], dtype=np.uint64)}
    p = st.save_checkpoint(out, key, state, "abc")
    assert p == tmp_path / "out.h5.ckpt" / "D2_L8_R0.3_s1.npz"
    assert [q.name for q in p.parent.iterdir()] == [p.name]  # no temporary left
    got = st.load_checkpoint(out, key, "abc")
    assert got.keys() == state.keys()
    for k in state:
        assert got[k].dtype == state[k].dtype and got[k].tobytes() == state[k].tobytes()
    assert st.load_checkpoint(out, key, "other-hash") is None  # another model's state is never used
    assert st.load_checkpoint(out, (2, 8, 0.3, math.nan, 2), "abc") is None
    assert st.checkpoint_keys(out) == {"D2_L8_R0.3_s1"}
    st.remove_checkpoint(out, key)
    assert st.load_checkpoint(out, key, "abc") is None and st.checkpoint_keys(out) == set()
    with pytest.raises(ValueError, match="reserved"):
        st.save_checkpoint(out, key, {"_hpcepm_key": np.zeros(1)}, "abc")


def test_summary_counts(tmp_path):
    path = tmp_path / "out.h5"
    _, info, tasks = make_job(tmp_path, samples=2)
    s = st.open_store(path, info, tasks)
    L = [t.key[1] for t in tasks]
    rows8 = [i for i, x in enumerate(L) if x == 8]
    rows12 = [i for i, x in enumerate(L) if x == 12]
    s.write_result(tasks[rows8[0]].key, fake_result(6, 1.0), rank=1, host="n1")
    s.write_result(tasks[rows12[0]].key, fake_result(6, 1.0), rank=2, host="n2")
    s.write_status(tasks[rows12[1]].key, st.CHECKPOINTED)
    s.write_status(tasks[rows12[2]].key, st.FAILED)
    s.close()
    st.save_checkpoint(path, tasks[rows12[1]].key, {"x": np.zeros(1)}, info.model_hash)
    sm = st.summary(path)
    assert sm.rows[(2, 8)] == {"total": 4, "done": 1, "pending": 3, "failed": 0, "checkpointed": 0,
                               "stopped": 0, "ckpt_files": 0}
    assert sm.rows[(2, 12)] == {"total": 4, "done": 1, "pending": 1, "failed": 1, "checkpointed": 1,
                                "stopped": 0, "ckpt_files": 1}
    assert sm.hosts == ["n1", "n2"] and sm.total["done"] == 2
    text = st.format_summary(sm)
    lines = text.splitlines()
    assert lines[2].split() == ["2", "8", "4", "1", "0", "3", "0", "0", "0"]
    assert lines[3].split() == ["2", "12", "4", "1", "0", "1", "1", "1", "1"]
    assert lines[4].split() == ["all", "8", "2", "0", "4", "1", "1", "1"]


def test_snapshots_and_avalanches(tmp_path):
    path = tmp_path / "out.h5"
    _, info, tasks = make_job(tmp_path, extra="snapshots: [0.02, 0.06]\navalanches: true")
    s = st.open_store(path, info, tasks)
    r = next(i for i, t in enumerate(tasks) if t.key[1] == 12)
    s.write_result(tasks[r].key, fake_result(6, 3.0, snapshots=2, L=12, avalanches=True), rank=1, host="h")
    s.close()
    with h5py.File(path, "r") as f:
        sg = f["snapshots"]
        np.testing.assert_array_equal(sg["gamma"][:], [0.02, 0.06])
        rows = sg["rows_D2_L12"][:]
        assert sg["counts_D2_L12"].shape == (len(rows), 2, 144)
        j = int(np.nonzero(rows == r)[0][0])
        assert (sg["counts_D2_L12"][j] == 3).all()
        assert (sg["counts_D2_L12"][(j + 1) % len(rows)] == -1).all()
        assert sorted(rows.tolist() + sg["rows_D2_L8"][:].tolist()) == list(range(len(tasks)))
    av = st.read_avalanches(path, tasks[r].key)
    assert av.dtype == AVALANCHE_DTYPE and av["events"].tolist() == [3]


WRITER = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    from test_store import make_job, fake_result
    from pathlib import Path
    from hpcepm.results import hdf5 as st
    tmp = Path({tmp!r})
    _, info, tasks = make_job(tmp, samples=60)
    s = st.open_store(tmp / "out.h5", info, tasks)
    print("open", flush=True)
    for r in range(len(tasks)):
        s.write_attempt(tasks[r].key, 1)
        s.write_result(tasks[r].key, fake_result(6, float(r)), rank=1, host="h")
        print(r, flush=True)
    s.close()
""")


def _check_done_rows_complete(path: Path) -> int:
    with h5py.File(path, "r") as f:
        status = f["tasks/status"][:]
        done = np.nonzero(status == st.DONE)[0]
        sigma, dn = f["obs/sigma"][:], f["obs/dn_max"][:]
        events = f["tasks/events"][:]
        for r in done:
            np.testing.assert_array_equal(sigma[r], r + np.arange(6.0))
            assert dn[r] == r + 0.3 and events[r] == r + 2
        assert set(np.unique(status)) <= {st.PENDING, st.DONE}
    return len(done)


def test_kill9_during_writes_leaves_done_rows_complete(tmp_path):
    """kill -9 of a serial writer after a random number of rows (seeded): the file opens, every done row is
    whole, and the rows the writer had finished are all there."""
    rng = random.Random(1234)
    script = WRITER.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    counts = []
    for _ in range(8):  # the creation is one write of the whole image (a few ms): aim early in it
        for p in tmp_path.iterdir():
            p.unlink()
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "open"
        written = rng.randint(1, 120)  # of 240 rows (the writer may run ahead of our reading)
        for _ in range(written):
            proc.stdout.readline()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        done = _check_done_rows_complete(tmp_path / "out.h5")
        assert done >= written, (written, done)  # every row the writer had finished is there
        counts.append(done)
        _, info, tasks = make_job(tmp_path, samples=60)
        st.open_store(tmp_path / "out.h5", info, tasks).close()  # and it can be resumed
    print("done rows at the kills:", counts, "of", len(tasks))
    assert any(0 < c < len(tasks) for c in counts), counts  # a kill landed mid-run, with rows done


def test_kill9_during_creation_leaves_no_broken_file(tmp_path):
    """A kill while the file is being created (~0.1 s here) leaves either no output or a complete one;
    the next open removes the temporary and creates the file whole. At least one kill must land while
    only the temporary exists."""
    script = WRITER.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    rng = random.Random(99)
    mid_creation = 0
    tries = 0
    # the creation is one write of the whole image (a few ms): aim early in it, at least 8 times and
    # until one kill has landed mid-creation (8 tries missed it once in ~10 suite runs)
    while tries < 8 or (mid_creation == 0 and tries < 60):
        tries += 1
        for p in tmp_path.iterdir():
            p.unlink()
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL)
        t0 = time.monotonic()
        while not list(tmp_path.glob("out.h5*")) and time.monotonic() - t0 < 30:
            time.sleep(0.001)
        assert list(tmp_path.glob("out.h5*")), "the writer never started creating its file"
        time.sleep(rng.uniform(0.0, 0.002))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        if (tmp_path / "out.h5").exists():
            _check_done_rows_complete(tmp_path / "out.h5")
        else:
            mid_creation += (tmp_path / "out.h5.tmp-create").exists()
        _, info, tasks = make_job(tmp_path, samples=60)
        st.open_store(tmp_path / "out.h5", info, tasks).close()
        assert not (tmp_path / "out.h5.tmp-create").exists()
        assert st.summary(tmp_path / "out.h5").total["total"] == len(tasks)
    assert mid_creation >= 1, f"no kill of {tries} landed during the creation"


def test_lock_output_is_exclusive(tmp_path):
    out = tmp_path / "sub" / "out.h5"
    held = st.lock_output(out)
    assert "pid" in (tmp_path / "sub" / "out.h5.lock").read_text()
    with pytest.raises(st.StoreError, match="in use by another campaign"):
        st.lock_output(out)
    held.close()
    st.lock_output(out).close()  # free again once the holder is gone


def test_provenance_times_are_fixed_width_utc():
    """utc_now() = %Y-%m-%dT%H:%M:%SZ, always 20 characters (rewritten in place in the file)."""
    from hpcepm.results import provenance

    now = provenance.utc_now()
    assert len(now) == 20 and now.endswith("Z")
    assert time.strptime(now, provenance.TIME_FORMAT)


def test_provenance_git_commit_and_versions(tmp_path):
    from hpcepm.results import provenance

    commit = provenance.git_commit()
    src = Path(provenance.__file__).resolve().parent
    head = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout: the commit must be known, "+dirty" iff tracked files changed
        dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        assert commit == head.stdout.strip() + ("+dirty" if dirty else "")
    else:
        assert commit == "unknown"
    assert provenance.git_commit(tmp_path) == "unknown"
    v = provenance.versions()
    for k in ("hpcepm", "python", "numpy", "pyfftw", "numba", "h5py", "hdf5", "mpi4py", "mpi_library",
              "mpi4py_build", "h5py_build", "h5py_mpi"):
        assert v[k], k
    assert v["hdf5"] == h5py.version.hdf5_version
    assert v["h5py_mpi"] == str(bool(h5py.get_config().mpi))


@pytest.mark.parametrize("tags, kind", [
    (["cp311-cp311-manylinux_2_17_x86_64", "cp311-cp311-manylinux2014_x86_64"], "wheel"),
    (["cp311-cp311-musllinux_1_2_x86_64"], "wheel"),
    (["cp311-cp311-linux_x86_64"], "source"),
    (["py3-none-any"], "pure"),
    (["cp311-cp311-macosx_11_0_arm64"], "macosx_11_0_arm64"),
    ([], "unknown"),
])
def test_build_kind_reads_the_wheel_platform_tag(tmp_path, monkeypatch, tags, kind):
    """provenance.build_kind: the platform tag of a distribution's WHEEL metadata says whether it came as a
    portable binary wheel (manylinux / musllinux) or was compiled on a machine for itself (linux_*)."""
    from hpcepm.results import provenance

    info = tmp_path / "fakepkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fakepkg\nVersion: 1.0\n")
    (info / "WHEEL").write_text("Wheel-Version: 1.0\n" + "".join(f"Tag: {t}\n" for t in tags))
    monkeypatch.syspath_prepend(str(tmp_path))
    assert provenance.build_kind("fakepkg") == kind
    assert provenance.build_kind("no-such-distribution-here") == "absent"


def test_build_kinds_of_mpi4py_and_h5py_match_what_is_loaded():
    """In a fresh process that loads both (MPI not initialized): h5py is a "wheel" iff the HDF5 library
    it maps comes from inside its wheel (auditwheel's h5py.libs/), and mpi4py iff its MPI module is the
    wheel's per-ABI one (MPI.openmpi.*.so, MPI.mpich.*.so); versions() says the same."""
    code = """
import json, mpi4py
mpi4py.rc.initialize = mpi4py.rc.finalize = False
import h5py
from mpi4py import MPI
from hpcepm.results.provenance import versions
maps = [ln.split()[-1] for ln in open("/proc/self/maps") if "/" in ln]
print(json.dumps({"v": versions(), "maps": sorted(set(maps)), "mpi": MPI.__file__}))
"""
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    hdf5 = [m for m in out["maps"] if "/libhdf5" in m]
    assert hdf5, out["maps"]
    assert out["v"]["h5py_build"] == ("wheel" if all("/h5py.libs/" in m for m in hdf5) else "source"), hdf5
    per_abi = Path(out["mpi"]).name.split(".")[1] in ("openmpi", "mpich", "mpiabi", "impi", "msmpi")
    assert out["v"]["mpi4py_build"] == ("wheel" if per_abi else "source"), out["mpi"]


def test_no_m_convention(tmp_path):
    """No M (variants without random thresholds): NaN in tasks/M, M = NaN in a task key, left out of the
    key string; None is not an encoding of it."""
    _, info, tasks = make_job(tmp_path)
    assert all(schema.no_m(t.key[3]) for t in tasks)
    st.open_store(tmp_path / "out.h5", info, tasks).close()
    t = st.read_table(tmp_path / "out.h5")
    assert np.isnan(t["tasks/M"]).all()
    assert schema.no_m(schema.NO_M) and not schema.no_m(1.25)
    with pytest.raises(TypeError):
        st.key_str((2, 16, 0.5, None, 3))


def test_status_codes_convention():
    """tasks/status: 0 pending, 1 done, 2 failed, 3 checkpointed; progress pending < failed < checkpointed
    < done (a task in several files keeps its most advanced copy)."""
    assert (st.PENDING, st.DONE, st.FAILED, st.CHECKPOINTED) == (0, 1, 2, 3)
    assert st.STATUS_NAMES == {0: "pending", 1: "done", 2: "failed", 3: "checkpointed"}
    order = sorted(schema.PROGRESS, key=schema.PROGRESS.get)
    assert order == [st.PENDING, st.FAILED, st.CHECKPOINTED, st.DONE]


def test_atomic_write_is_all_or_nothing(tmp_path):
    from hpcepm.tools.files import atomic_write

    target = tmp_path / "x.npz"
    target.write_bytes(b"old")

    def dying(tmp):
        tmp.write_bytes(b"half")
        raise OSError("disk full (simulated)")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, dying)
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["x.npz"]
    atomic_write(target, lambda tmp: tmp.write_bytes(b"new"))
    assert target.read_bytes() == b"new" and (target.stat().st_mode & 0o777) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npz"]


def test_required_column_missing_is_refused(tmp_path):
    """A result file without a built-in column is broken: refused before anything is written."""
    _, info, tasks = make_job(tmp_path)
    path = tmp_path / "out.h5"
    st.open_store(path, info, tasks).close()
    with h5py.File(path, "r+") as f:
        del f["obs/dn_max"]
    data = path.read_bytes()
    with pytest.raises(st.StoreError, match="broken result file, no obs/dn_max"):
        st.open_store(path, info, tasks)
    assert path.read_bytes() == data
