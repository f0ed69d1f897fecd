"""Peak bytes per worker for the planner: what only a plan adds to the engine's own inventory.

Every array a worker holds, and its transients, are hpcepm.model.memory's (worker_arrays: held + the
largest transient, in the job's precision). The planner adds:

    baseline     the resident size of a worker process before its first task (Python, numpy, numba's
                 loaded code, pyFFTW, h5py, mpi4py): measured once per machine (calibration file,
                 `baseline_rss`)
    cached       what a worker keeps of the shapes it ran before: make_kernel's g and Ghat (float64),
                 the kernel tables and the FFT buffers, each while its lru cache (model.memory.CACHED:
                 16 kernels, 2 tables, 4 FFT plans) still holds it, and what each entry holds beside
                 its arrays (ENTRY_BYTES, CHUNKED_PLAN_BYTES)

    peak of a shape  = baseline + held + largest transient
    job peak         = max over its shapes X of (peak of X + carry(X)): `job_peak_bytes`
    carry(X)         = sum over the caches c of the OTHERS[c] largest cached_c of the job's other shapes

A worker runs its shapes in whatever order it is handed them, and no order is assumed: the master hands
tasks out by the planner's predicted seconds (hpcepm.campaign.scheduler.todo_order), so the stopped
samples of a large L come after the full curves of a smaller one (paper-2d: L = 4096, 2048, 4096, 2048,
1024, ...), each worker gets its own subsequence of that, a shard is dealt by Task.cost, and the order
depends on the calibration the run finds. carry(X) is what the caches can hold of other shapes at once
while X runs (OTHERS, the lru rules of model/kernel.py and model/propagator.py):

    kernel   CACHED kernel + CACHED table - 1 = 17: the 16 kernels of make_kernel, whose entry of X may have
             dropped out (a shape whose table and FFT plan are cached does not ask make_kernel again), and
             the other cached table, whose float64 rows are a view of its kernel's g
    table    CACHED table - 1 = 1: X's own table is the newest entry (its Propagator asks for it first)
    fft      CACHED fft = 4: X's own plan joins at its first FFT step; until then 4 others can be cached

Sizes of files are not here: checkpoints and avalanche lists are hpcepm.results.sidecar's, the result
file hpcepm.results.layout.file_bytes (hpcepm.campaign.preflight.file_bytes for a job).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from ..model import memory as engine_memory
from ..model import variants
from ..model.fftpath import SPLIT_MIN_N
from ..model.memory import CACHED, Array
from ..model.precisions import DEFAULT as DEFAULT_PRECISION

# which lru cache keeps which part of a shape (model.memory.CACHED's keys)
_CACHE_OF = {"g, Ghat (make_kernel)": "kernel", "layout table": "table",
             "real buffer, half-spectrum, Ghat / N": "fft"}
# What a cache entry keeps beside its arrays (object headers, the FFTW plan objects; a chunked plan, from
# N = fftpath.SPLIT_MIN_N on, also its chunk counts and row minima 8 N / L). Measured with tracemalloc
# after one task, each cache cleared in turn: kernel +568 B, table +232 B, FFT plan +4.3 KiB (2D L = 128)
# and +127 KiB (2D L = 512, chunked: 4 x 32 FFTW plans).
ENTRY_BYTES = {"kernel": 1 << 10, "table": 1 << 10, "fft": 16 << 10}
CHUNKED_PLAN_BYTES = 256 << 10


@dataclass
class MemoryEstimate:
    dim: int
    L: int
    baseline: int
    held: int
    transient: int
    transient_phase: str
    cached: dict[str, int]  # bytes of this shape that stay cached after its tasks, by lru cache
    arrays: list[Array] = field(repr=False)

    @property
    def peak(self) -> int:
        return self.baseline + self.held + self.transient


def estimate_task(params: Any, baseline: int = 0) -> MemoryEstimate:
    """Peak bytes of one worker on a task of `params` (a SampleParams): baseline + held + the largest
    transient (model.memory.worker_arrays)."""
    arrays = engine_memory.worker_arrays(params)
    trans = engine_memory.transients(arrays)
    phase = max(trans, key=lambda k: trans[k])
    cached = dict.fromkeys(CACHED, 0)
    for a in arrays:
        if a.phase == "held" and a.name in _CACHE_OF:
            cached[_CACHE_OF[a.name]] += a.nbytes
    for c in cached:
        if c != "kernel" or cached[c]:  # make_kernel's entry: float64 only (the inventory's kernel line)
            cached[c] += ENTRY_BYTES[c]
    if int(params.N) >= SPLIT_MIN_N:
        cached["fft"] += CHUNKED_PLAN_BYTES - ENTRY_BYTES["fft"]
    return MemoryEstimate(int(params.dim), int(params.L), baseline, engine_memory.held_bytes(arrays),
                          trans[phase], phase, cached, arrays)


def estimate(dim: int, L: int, *, baseline: int = 0, K: int = 200, precision: str = DEFAULT_PRECISION,
             variant: str = variants.DEFAULT, snapshots: int = 0, avalanches: bool = False) -> MemoryEstimate:
    """estimate_task for a task of (dim, L) with K + 1 grid strains of 0.01 and `snapshots` snapshot
    strains (benchmarks and tests: the planner passes the job's own parameters)."""
    from ..model.sample import SampleParams

    decl = variants.get(variant)
    g = K * 0.01
    p = SampleParams(dim=dim, L=L, R=decl.fixed_R or 0.3, variant=variant, M=1.0 if decl.uses_M else None,
                     gamma_max=g, dgamma=0.01, precision=precision, avalanches=avalanches,
                     snapshots=tuple(g * (i + 1) / (snapshots + 1) for i in range(snapshots)))
    return estimate_task(p, baseline)


# Entries of other shapes each lru cache can hold while a shape runs, in any order (module docstring).
OTHERS = {"kernel": CACHED["kernel"] + CACHED["table"] - 1, "table": CACHED["table"] - 1,
          "fft": CACHED["fft"]}


def carry_bytes(others: Sequence[MemoryEstimate]) -> int:
    """What the caches can hold at once of `others` (the job's shapes other than the one running), in
    whatever order the worker ran them: sum over the caches c of the OTHERS[c] largest others' cached[c]."""
    return sum(sum(sorted((o.cached[c] for o in others), reverse=True)[:k]) for c, k in OTHERS.items())


def job_peak_bytes(params: Sequence[Any], *, baseline: int = 0) -> tuple[int, tuple[int, int]]:
    """(peak bytes per worker over the whole job, the (dim, L) where it is reached); `params`: one
    SampleParams per shape. max over the shapes X of (X's peak + carry_bytes(the other shapes)), which
    holds for every order a worker may run them in (module docstring)."""
    ests = [estimate_task(p, baseline) for p in params]
    best, where = 0, (ests[0].dim, ests[0].L) if ests else (0, 0)
    for i, est in enumerate(ests):
        total = est.peak + carry_bytes(ests[:i] + ests[i + 1:])
        if total > best:
            best, where = total, (est.dim, est.L)
    return best, where
