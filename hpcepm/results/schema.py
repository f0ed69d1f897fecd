"""The result-file format in one place (docs/FORMAT.md): names, versions, status codes, columns, task key
strings, the "no M" rule, root attributes and the one read-only opener.

Everything that writes or reads a result file asks this module: the store (hdf5.py), hpcepm-merge
(merge.py), --status (summary.py), the analysis reader (hpcepm/analysis/reader.py) and the hpcepm-run
files (single.py). The per-task values the engine computes are declared in hpcepm/model/outputs.py;
`columns()` turns them into file columns next to the store's own (task key, seed key, run bookkeeping).

Conventions:

    file            format = "hpcepm-results", format_version = 1 (readers take 1..FORMAT_VERSION)
    status          tasks/status: 0 pending, 1 done, 2 failed, 3 checkpointed; a row's status is written
                    last, so a done row is complete. PROGRESS orders them pending < failed <
                    checkpointed < done (a task seen in several files keeps its most advanced copy)
    no M            outside variant random_thresholds a task has no M: tasks/M holds NaN in files, and a
                    task key (dim, L, R, M, sample) carries M = NaN in Python (NO_M); the key string
                    leaves M out. NaN != NaN, so rows are matched by key string, never by tuple
    key string      key_str(key) = hpcepm.job.tasks.key_string: "D2_L16_R0.5_s3", "D3_L8_R0.45_M1.25_s1"
    threads         job-wide, not part of the model hash (every count gives the same bits): root
                    attribute `threads`. Files written by
                    hpcepm 0.1 have instead a tasks/threads column (THREADS_V0_1); they are read,
                    extended (new rows get the column filled) and merged as they are
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..job.tasks import key_string
from ..model import outputs
from . import provenance

FORMAT = "hpcepm-results"
FORMAT_VERSION = 1
SINGLE_FORMAT = "hpcepm-run"  # the one-sample files of hpcepm-run (single.py)
SINGLE_FORMAT_VERSION = 1

PENDING, DONE, FAILED, CHECKPOINTED = 0, 1, 2, 3
STATUS_NAMES = {PENDING: "pending", DONE: "done", FAILED: "failed", CHECKPOINTED: "checkpointed"}
PROGRESS = {PENDING: 0, FAILED: 1, CHECKPOINTED: 2, DONE: 3}

NO_M = math.nan
HOST_LEN = 64


class StoreError(InputError):
    """An output file that cannot be used for this job (another job, another format, unreadable)."""


@dataclass(frozen=True)
class JobInfo:
    """What the file records about the job (root attributes). `model_hash` is Job.model_hash()."""

    name: str
    yaml_text: str
    model_hash: str
    variant: str
    seed: int


def job_info(job: Any) -> JobInfo:
    """The JobInfo of a hpcepm.job.Job."""
    return JobInfo(name=job.name, yaml_text=job.text, model_hash=job.model_hash(), variant=job.variant,
                   seed=int(job.seed))


@dataclass(frozen=True)
class Column:
    """One tasks/* or obs/* dataset. kind: "scalar" (T,), "curve" (T, K+1) on /grid/gamma, "seed" (T, 5).
    run: records how the task ran, not what it computed (merge does not compare it). output: the
    declaration it stores (None for the store's own columns)."""

    group: str
    name: str
    dtype: str
    fill: Any
    units: str
    long_name: str
    kind: str = "scalar"
    run: bool = False
    required: bool = True
    output: outputs.Output | None = None

    @property
    def path(self) -> str:
        return f"{self.group}/{self.name}"


def _task_col(name: str, dtype: str, fill: Any, long_name: str, **kw: Any) -> Column:
    return Column("tasks", name, dtype, fill, kw.pop("units", "1"), long_name, **kw)


# The task key, in key order; written once, at creation (or extension).
KEY_COLUMNS = (
    _task_col("dim", "i1", 0, "lattice dimension D"),
    _task_col("L", "i4", 0, "linear lattice size", units="sites"),
    _task_col("R", "f8", math.nan, "disorder strength R (width of the initial stress distribution)"),
    _task_col("M", "f8", math.nan, "mean initial threshold M (random_thresholds only, else NaN)"),
    _task_col("sample", "i4", -1, "sample index within (D, L, R, M)"),
)
SEED_KEY = _task_col("seed_key", "i8", 0,
                     "SeedSequence spawn_key of the task (entropy = root attribute seed)", kind="seed")
STATUS = _task_col("status", "i1", PENDING, "0 pending, 1 done, 2 failed, 3 checkpointed")
# Bookkeeping of the run that wrote a row (run columns).
ATTEMPTS = _task_col("attempts", "i2", 0, "times the task was started (resumes included)", run=True)
RANK = _task_col("rank", "i4", -1, "MPI rank that ran the task", run=True)
HOST = _task_col("host", f"S{HOST_LEN}", b"", "host that ran the task", run=True)
THREADS_V0_1 = _task_col("threads", "i2", 0, "FFTW threads of the engine (part of the model: may change last "
                         "bits)")


def output_column(o: outputs.Output) -> Column:
    """The file column of a declared output."""
    return Column(o.group, o.name, o.dtype, o.fill, o.units, o.long_name, kind=o.kind, run=o.run,
                  required=o.required, output=o)


def output_columns() -> tuple[Column, ...]:
    """The columns of every declared output (hpcepm.model.outputs.declared()), in declaration order."""
    return tuple(output_column(o) for o in outputs.declared())


def columns() -> tuple[Column, ...]:
    """Every tasks/* and obs/* column of a new file, in creation order."""
    return (*KEY_COLUMNS, SEED_KEY, STATUS, ATTEMPTS, RANK, HOST, *output_columns())


def run_columns() -> frozenset[str]:
    """Paths that may differ between two runs of one task: the run columns and tasks/status."""
    return frozenset({STATUS.path} | {c.path for c in columns() if c.run})


# ------------------------------------------------------------------------------------------ task keys


def key_str(key: Sequence[Any]) -> str:
    """Canonical text of a task key (dim, L, R, M, sample), M = NaN when there is none (module docstring)."""
    return key_string(*key)


def no_m(M: float) -> bool:
    """True when M stands for "no M" (NaN, the one encoding)."""
    return math.isnan(float(M))


def file_keys(f: Any) -> list[str]:
    """key_str of every row of an open file, in row order."""
    t = f["tasks"]
    cols = [t[c.name][:] for c in KEY_COLUMNS]
    return [key_str(k) for k in zip(*cols, strict=True)]


def task_values(tasks: Sequence[Any]) -> dict[str, np.ndarray]:
    """The key columns, seed_key and (for files written by 0.1) threads of `tasks`, by column name."""
    keys = [t.key for t in tasks]
    out = {c.name: np.asarray([k[j] for k in keys], dtype=c.dtype) for j, c in enumerate(KEY_COLUMNS)}
    seeds = [tuple(int(x) for x in t.seed.spawn_key) for t in tasks]
    if len({len(s) for s in seeds}) > 1:
        raise ValueError("tasks: seed spawn keys of different lengths")
    out[SEED_KEY.name] = np.asarray(seeds, dtype=SEED_KEY.dtype)
    out[THREADS_V0_1.name] = np.asarray([t.params.threads for t in tasks], dtype=THREADS_V0_1.dtype)
    return out


# ------------------------------------------------------------------------------------------ job-wide


def grid_of(tasks: Sequence[Any]) -> tuple[np.ndarray, float]:
    """The file's strain grid gamma_k = k * dgamma, k = 0..max K over tasks, and dgamma.

    All tasks must share dgamma (ValueError naming dgamma otherwise).
    """
    if not tasks:
        raise ValueError("tasks: the job has no tasks")
    dgs = {float(t.params.dgamma) for t in tasks}
    if len(dgs) != 1:
        raise ValueError(f"dgamma must be the same for every ensemble of a job, got {sorted(dgs)}")
    dgamma = dgs.pop()
    K = max(t.params.K for t in tasks)
    return np.arange(K + 1, dtype=np.float64) * dgamma, dgamma


def snapshot_grid(tasks: Sequence[Any]) -> tuple[float, ...]:
    """The job's snapshot strains (() when it asks for none); ValueError if the ensembles differ."""
    snaps = {tuple(t.params.snapshots) for t in tasks}
    if snaps == {()}:
        return ()
    if len(snaps) != 1:
        raise ValueError("snapshots must be the same strains for every ensemble of a job")
    return snaps.pop()


def job_threads(tasks: Sequence[Any]) -> int:
    """The FFTW threads of every task (root attribute threads); ValueError if they differ."""
    threads = {int(t.params.threads) for t in tasks}
    if len(threads) != 1:
        raise ValueError(f"threads must be the same for every task of a job, got {sorted(threads)}")
    return threads.pop()


def root_attrs(info: JobInfo, tasks: Sequence[Any]) -> dict[str, Any]:
    """Root attributes of a new file (computed once, on rank 0, then broadcast: collective writes
    need the same values on every rank)."""
    grid, dgamma = grid_of(tasks)
    now = provenance.utc_now()
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "job_name": info.name, "job_yaml": info.yaml_text,
        "job_hash": info.model_hash, "variant": info.variant, "seed": int(info.seed),
        "hpcepm_version": provenance.versions()["hpcepm"], "git_commit": provenance.git_commit(),
        "versions": provenance.versions_json(), "created": now, "updated": now,
        "gamma_max": float(grid[-1]), "dgamma": dgamma, "threads": job_threads(tasks),
    }


# ------------------------------------------------------------------------------------------ reading


def open_ro(path: str | Path):
    """Open read-only without taking the HDF5 file lock (a running campaign may hold the file open for
    writing); falls back to a plain open where h5py or HDF5 is too old for the locking argument.
    OSError if the file is not HDF5."""
    import h5py

    try:
        return h5py.File(path, "r", locking=False)
    except (TypeError, ValueError):  # pragma: no cover - h5py or HDF5 without file locking control
        return h5py.File(path, "r")


_TRUNCATED = re.compile(r"truncated file: eof = (\d+),.*?stored_eof = (\d+)")


def open_problem(exc: BaseException) -> str:
    """Why h5py could not open a file, in words (a truncated file: its size and the size it should have)."""
    m = _TRUNCATED.search(str(exc))
    if m:
        return (f"truncated: the file has {int(m.group(1)):,} bytes, its header says {int(m.group(2)):,} (an "
                "incomplete copy, or written onto a full disk)")
    return f"not a readable HDF5 file ({exc})"


def attr_value(v: Any) -> Any:
    """An HDF5 attribute as a plain Python value (bytes decoded, numpy scalars unwrapped)."""
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return v.item() if isinstance(v, np.generic) else v


def attr_str(v: Any) -> str:
    return str(attr_value(v))


def format_problem(f: Any) -> str | None:
    """Why an open HDF5 file is not a result file this hpcepm reads, or None."""
    fmt = attr_value(f.attrs.get("format", ""))
    if fmt != FORMAT:
        return f"not an {FORMAT} file (format={fmt!r})"
    try:
        version = int(attr_value(f.attrs["format_version"]))
    except (KeyError, TypeError, ValueError):
        return "root attribute 'format_version' is missing or not an integer"
    if version > FORMAT_VERSION:
        return f"format_version {version} is newer than this hpcepm reads ({FORMAT_VERSION}); upgrade hpcepm"
    if version < 1:
        return f"format_version {version} is not a valid version"
    return None


def check_format(f: Any, where: str | Path, error: type[Exception] = StoreError) -> None:
    """Raise `error("<where>: <problem>")` unless `f` is a result file this hpcepm reads."""
    problem = format_problem(f)
    if problem is not None:
        raise error(f"{where}: {problem}")


# ------------------------------------------------------------------------------------------ an existing file


def check_compatible(path: str | Path, info: JobInfo, tasks: Sequence[Any]) -> list[int]:
    """Refuse (StoreError) an existing file written by another job or format; else the indices (into
    `tasks`) of the tasks it does not hold yet. Opens read-only; never modifies the file."""
    return inspect(path, info, tasks)[0]


def inspect(path: str | Path, info: JobInfo, tasks: Sequence[Any]) -> tuple[list[int], list[str]]:
    """check_compatible's checks; also the paths of declared columns the file lacks (to be added)."""
    try:
        f = open_ro(path)
    except OSError as exc:
        raise StoreError(f"output {path}: exists but is {open_problem(exc)}; "
                         "move it away or choose another output path") from exc
    with f:
        check_format(f, f"output {path}")
        old = attr_str(f.attrs.get("job_hash", ""))
        if old != info.model_hash and old not in _accepted_hashes(info):  # 0.1 hashes had threads
            changed = model_changes(attr_str(f.attrs.get("job_yaml", "")), info.yaml_text)
            raise StoreError(
                f"output {path}: holds results of another model "
                f"(job_hash {old[:12]}... != {info.model_hash[:12]}...): the model part of the job "
                + (f"differs from the file's job: {changed} (file -> this job)" if changed else
                   _unchanged_text_note(info))
                + "; use another output path, or restore the job that wrote it")
        grid, _ = grid_of(tasks)
        fgrid = f["grid/gamma"][:]
        if fgrid.shape[0] < grid.shape[0] or not np.array_equal(fgrid[: grid.shape[0]], grid):
            raise StoreError(f"output {path}: its strain grid ({fgrid.shape[0]} points) does not hold "
                             f"this job's grid ({grid.shape[0]} points)")
        fsnaps = tuple(float(x) for x in f["snapshots/gamma"][:]) if "snapshots" in f else ()
        if fsnaps != snapshot_grid(tasks):
            raise StoreError(f"output {path}: its snapshot strains differ from this job's")
        lacking = [c for c in columns() if c.path not in f]
        broken = [c.path for c in lacking if c.required]
        if broken:
            raise StoreError(f"output {path}: broken result file, no {', '.join(broken)}")
        keys = file_keys(f)
        have = set(keys)
        _check_stop_rules(f, path, keys, tasks)
    return [i for i, t in enumerate(tasks) if key_str(t.key) not in have], [c.path for c in lacking]


__all__ = [
    "FORMAT", "FORMAT_VERSION", "SINGLE_FORMAT", "SINGLE_FORMAT_VERSION", "PENDING", "DONE", "FAILED",
    "CHECKPOINTED", "STATUS_NAMES", "PROGRESS", "NO_M", "HOST_LEN", "StoreError", "JobInfo", "job_info",
    "Column",
    "KEY_COLUMNS", "SEED_KEY", "STATUS", "ATTEMPTS", "RANK", "HOST", "THREADS_V0_1", "output_column",
    "output_columns", "columns", "run_columns", "key_str", "no_m", "file_keys", "task_values", "grid_of",
    "snapshot_grid", "job_threads", "root_attrs", "open_ro", "open_problem", "attr_value", "attr_str",
    "format_problem",
    "check_format", "check_compatible", "inspect", "model_changes", "stop_codes",
]


def stop_codes(f: Any) -> np.ndarray:
    """obs/stop of every row of an open file: the stop rule's code (hpcepm.model.stops); a file written
    before the column holds stops.LEGACY_CODE (a run to gamma_max) everywhere."""
    from ..model import stops

    n = f[STATUS.path].shape[0]
    return np.asarray(f["obs/stop"][...]) if "obs/stop" in f else np.full(n, stops.LEGACY_CODE)


def _check_stop_rules(f: Any, path: str | Path, keys: list[str], tasks: Sequence[Any]) -> None:
    """Refuse a file whose done rows ran with another stop rule than this job gives their task: a point
    must never mix stopped and full samples silently (hpcepm.model.stops; a file without obs/stop ran
    every sample to gamma_max)."""
    from ..model import stops

    want = {key_str(t.key): stops.get(t.params.stop).code for t in tasks}
    done = f[STATUS.path][:] == DONE
    codes = stop_codes(f)
    bad = [(k, stops.by_code(c).name) for k, c, d in zip(keys, codes, done, strict=True)
           if d and k in want and stops.by_code(c).code != want[k]]
    if bad:
        k, had = bad[0]
        now = next(t.params.stop for t in tasks if key_str(t.key) == k)
        raise StoreError(
            f"output {path}: {len(bad)} done task(s) ran with another stop rule than this job gives them "
            f"(e.g. {k}: done with stop {had}, the job says stop {now}); a point cannot mix the rules and a "
            "stopped sample cannot be continued: restore the ensemble's stop, or use another output path")


def model_changes(file_yaml: str, job_yaml: str) -> str:
    """The keys of the model part (hpcepm.job.Job.model) whose values differ between the job text a file
    stores (its `job_yaml`) and `job_yaml`, as "key old -> new, ..."; "" when the file's text is not a
    job this hpcepm reads, or no key differs."""
    from ..job.jobfile import JobError, JobWarning, parse_job

    try:
        with warnings.catch_warnings():  # the job's own warnings were given when it was loaded
            warnings.simplefilter("ignore", JobWarning)
            was = parse_job(file_yaml, Path(os.sep), source="job_yaml").model()
            now = parse_job(job_yaml, Path(os.sep), source="job").model()
    except JobError:
        return ""
    keys = sorted(was.keys() | now.keys())
    return ", ".join(f"{k} {was.get(k, '(none)')} -> {now.get(k, '(none)')}" for k in keys
                     if was.get(k) != now.get(k))


def _unchanged_text_note(info: JobInfo) -> str:
    """The refusal's words when no model key of the two job texts differs under this hpcepm: the file was
    written by one whose model part differed; where this job runs the lazy engine path, most likely the
    eager path at those sizes (the convention "engine path" of hpcepm.job.jobfile)."""
    from ..job.jobfile import JobError, JobWarning, parse_job

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", JobWarning)
            lazy = "engine_path" in parse_job(info.yaml_text, Path(os.sep), source="job").model()
    except JobError:
        lazy = False
    if lazy:
        return ("runs the lazy engine path at some of its lattices (model key engine_path), and the file "
                "was written by another engine path or revision of it (an earlier hpcepm: the eager path)")
    return "(variant, seed, grid, precision, ...) changed"


def _accepted_hashes(info: JobInfo) -> frozenset[str]:
    """Every job_hash a file of this job may carry (hpcepm.job.jobfile.accepted_hashes: the current hash
    and the hpcepm 0.1 hashes, which included threads); empty when the recorded text is not a job."""
    from ..job.jobfile import JobError, accepted_hashes

    try:
        return accepted_hashes(info.yaml_text)
    except JobError:
        return frozenset()
