"""What a job may ask of one machine, checked from the job alone, before its task list is built.

Conventions (each pinned by a test of the same name in tests/test_faults.py):

    task limit          a job has at most MAX_TASKS = 1,000,000 tasks. Why: every rank holds the task list
                        (~0.75 KB per task in memory; building 100,000 tasks takes 5-6 s), and one result
                        file holds one row per task; beyond that, split the job into several jobs
                        (each its own output) or raise the limit here
    task count          sum over ensembles and L of (number of R or M values) x samples[L]
                        (Job.n_tasks), per (D, L) with `task_counts`; a shard i/n holds
                        ceil(count / n) tasks of each (D, L) at most
    workers' memory     workers on one machine x memory_per_worker of the largest lattice
                        (hpcepm.job.jobfile.memory_per_worker, the one per-worker estimate)
                        <= the machine's physical memory
    file blocks         every file beside the result file takes whole 4 KiB blocks

The sizes of the checkpoints and avalanche lists are hpcepm.results.sidecar's (checkpoint_bytes,
avalanche_bytes), the result file's hpcepm.results.layout.file_bytes; the pre-flight
(hpcepm.campaign.preflight) rounds each to whole blocks and compares their sums with the free space of
the output's file system.
"""

from __future__ import annotations

import math
import os
from typing import Any

from .jobfile import Job, JobError, memory_per_worker, physical_memory

MAX_TASKS = 1_000_000
BLOCK = 4096


def _values(e: Any) -> tuple[float, ...]:
    return e.M if e.M is not None else e.R


def blocks(n: int) -> int:
    """`n` bytes rounded up to whole BLOCKs (an empty file still takes one)."""
    return max(1, math.ceil(n / BLOCK)) * BLOCK


def task_counts(job: Job, shard: tuple[int, int] | None = None) -> dict[tuple[int, int], int]:
    """Tasks per (D, L) of the job (of shard (i, n): ceil(count / n), an upper bound), without building
    the task list."""
    out: dict[tuple[int, int], int] = {}
    for e in job.ensembles:
        for L in e.L:
            out[(e.dim, L)] = out.get((e.dim, L), 0) + len(_values(e)) * e.samples[L]
    if shard is not None:
        n = shard[1]
        out = {k: -(-v // n) for k, v in out.items()}
    return out


def check_task_count(job: Job, limit: int = MAX_TASKS) -> int:
    """The job's task count; JobError naming the largest ensemble if it exceeds `limit`."""
    per = [sum(len(_values(e)) * e.samples[L] for L in e.L) for e in job.ensembles]
    total = sum(per)
    if total > limit:
        i = max(range(len(per)), key=per.__getitem__)
        e = job.ensembles[i]
        what = f"{len(e.L)} L x {len(_values(e))} {'M' if e.M is not None else 'R'} values"
        samples = sorted(set(e.samples.values()))
        raise JobError(
            f"ensembles[{i}].samples",
            f"the job has {total:,} tasks (ensembles[{i}]: {what}, samples {samples[0]:,}"
            f"{'..' + format(samples[-1], ',') if len(samples) > 1 else ''}), more than the "
            f"{limit:,} a job may have: split it into several jobs, each with its own output", job.source)
    return total


def params_by_size(job: Job) -> dict[tuple[int, int], Any]:
    """One SampleParams per (D, L) of the job (what the size estimates need: N, precision, snapshots,
    avalanches, gamma_max)."""
    out = {}
    for e in job.ensembles:
        for L in e.L:
            out.setdefault((e.dim, L), job.params(e.dim, L, _values(e)[0], R=e.R[0]))
    return out


def local_workers(size: int) -> int:
    """Workers of this run on this machine, from the launcher's environment (OpenMPI, MPICH, SLURM);
    the master does not count. 1 for one process."""
    if size <= 1:
        return 1
    for var in ("OMPI_COMM_WORLD_LOCAL_SIZE", "MPI_LOCALNRANKS", "SLURM_NTASKS_PER_NODE"):
        try:
            here = int(os.environ[var].split("(")[0].split(",")[0])
        except (KeyError, ValueError):
            continue
        return max(1, min(here, size) - 1)  # rank 0 (the master) is on this machine
    return size - 1


def check_workers_memory(job: Job, workers: int, available: int | None = None) -> None:
    """JobError if `workers` workers of the job's largest lattice do not fit this machine's memory."""
    available = physical_memory() if available is None else available
    if available is None or workers <= 1:  # one worker: load_job checked it
        return
    (dim, L), p = max(params_by_size(job).items(), key=lambda kv: memory_per_worker(kv[1]))
    need = memory_per_worker(p)
    if workers * need > available:
        raise JobError("", f"{workers} workers on this machine each need about {_gib(need)} for L={L} in "
                           f"{dim}D, {_gib(workers * need)} in all, more than this machine's "
                           f"{_gib(available)}: run fewer ranks per node", job.source)


def check_image_memory(file_bytes: int, available: int | None = None) -> None:
    """JobError if the result file's image (built in memory by rank 0, twice for an extension) cannot fit."""
    available = physical_memory() if available is None else available
    if available is not None and 2 * file_bytes > available:
        raise JobError("", f"the result file would take about {_gib(file_bytes)}; creating it needs twice "
                           f"that in memory, more than this machine's {_gib(available)}: split the job")


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


__all__ = [
    "MAX_TASKS", "task_counts", "check_task_count", "params_by_size", "local_workers", "check_workers_memory",
    "check_image_memory", "blocks",
]
