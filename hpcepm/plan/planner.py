"""What a job will cost, per (D, L) and in total, and how it maps onto a SLURM allocation.

Per (D, L): the job's tasks there, the predicted seconds per sample (the mean over its R values of the
cost model's prediction, with its 2-sigma range t exp(-+2 sigma): the model's sigma is that of ln t),
the sample-to-sample spread, the core-hours (seconds x FFTW threads,
what an allocation is charged), the peak memory of one worker (memory.py) and the size of one checkpoint.
Totals: core-hours (errors added linearly: one model makes every point's error move together), the
result file, and the checkpoint space (one file per running task).

SLURM (`--slurm ntasks=N,cpus-per-task=T,time=HH:MM:SS[,nodes=K][,mem=256G]`):
    workers       campaign.sbatch: W = N - 1 (rank 0 is the master); per node ceil(N / K) ranks, so
                  busy cores per node = min(ceil(N / K), W) x T: the bandwidth slow-down of the cost model
                  is applied at that occupancy
    wall          the makespan of largest-first list scheduling of every task (their predicted times) on
                  W workers, as the campaign's master hands them out
    requeues      one run computes for time - LEAD_S (the scripts' --signal=B:USR1@300) - STARTUP_S before
                  it checkpoints: runs = ceil(makespan / that), requeues = runs - 1 (each costs about
                  LEAD_S + REQUEUE_DELAY_S of elapsed time; the queue wait is not predicted)
    array         array.sbatch runs one process per element with T threads: the smallest n for which the
                  largest shard (tasks dealt round-robin largest first, as tasks.shard does) fits in one run
    warnings      a sample longer than one run (it continues from its checkpoint after each requeue),
                  more requeues than HPCEPM_MAX_REQUEUES (50), memory per node above mem=, the periodic
                  checkpoint traffic, a node busier than the calibration machine measured
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import memory
from .costmodel import CostModel
from .slurm import (
    CHECKPOINT_EVERY_S,
    LEAD_S,
    MAX_REQUEUES,
    REQUEUE_DELAY_S,
    STARTUP_S,
    SlurmShape,
    array_size,
    makespan,
    shard_max,
)

# ------------------------------------------------------------------------------------------------ plan


@dataclass
class Row:
    dim: int
    L: int
    n_x: int
    x_min: float
    x_max: float
    tasks: int
    sec: float  # mean predicted seconds per sample (over the tasks of this L)
    sec_sigma: float  # one sigma of that mean (relative sigma of ln t, times sec)
    sec_lo: float  # the 2-sigma range, sec exp(-+2 sigma_ln), averaged over the tasks like sec
    sec_hi: float
    sec_max: float  # the largest point's mean
    cv: float
    core_h: float
    core_h_sigma: float
    core_h_lo: float
    core_h_hi: float
    mem_worker: int
    ckpt_bytes: int
    file_bytes: int  # this L's share of the result file: its size less that of the file without this L
    notes: list[str] = field(default_factory=list)
    stop: str = ""  # the stop rule of an ensemble's part ('' for a (D, L) row that sums several)
    parts: list[Row] = field(default_factory=list)  # one per ensemble of this (D, L), when 2 or more


@dataclass
class Plan:
    job: str
    variant: str
    gamma_max: float
    threads: int
    model_source: str
    rows: list[Row]
    tasks: int
    core_h: float
    core_h_sigma: float
    core_h_lo: float
    core_h_hi: float
    file_bytes: int
    ckpt_space: int
    mem_peak: int
    mem_peak_shape: tuple[int, int]
    busy: int
    notes: list[str]
    slurm: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)
    machine_factor: dict[str, dict[str, Any]] = field(default_factory=dict)  # D -> the result files' factor
    task_seconds: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    forecast: Any = None  # forecast.Forecast: the errors the job will measure (set by the CLI's --plan)


def _row(dim: int, L: int, xs: list[float], pts: dict, preds: dict, threads: int, mem: int, ckpt: int) -> Row:
    """The Row of these control values of (dim, L): task-weighted means of the predictions (module
    docstring); file_bytes is filled in by plan_job."""
    n_tot, s_tot, sig_tot, lo_tot, hi_tot, s_max, cvs, rnotes = 0, 0.0, 0.0, 0.0, 0.0, 0.0, [], []
    for x in xs:
        n, pr = pts[(dim, L, x)], preds[x]
        n_tot += n
        s_tot += n * pr.seconds
        sig_tot += n * pr.sigma
        lo_tot += n * pr.seconds * math.exp(-2 * pr.rel_sigma)
        hi_tot += n * pr.seconds * math.exp(2 * pr.rel_sigma)
        s_max = max(s_max, pr.seconds)
        cvs.append(pr.cv)
        rnotes += [m for m in pr.notes if m not in rnotes]
    h = threads / 3600
    return Row(dim, L, len(xs), xs[0], xs[-1], n_tot, s_tot / n_tot, sig_tot / n_tot, lo_tot / n_tot,
               hi_tot / n_tot, s_max, float(np.mean(cvs)), s_tot * h, sig_tot * h, lo_tot * h, hi_tot * h,
               mem, ckpt, 0, rnotes)


def _without(counts: dict, key: tuple[int, int]) -> dict:
    return {k: n for k, n in counts.items() if k != key}


def plan_job(
    job, model: CostModel, model_source: str, slurm: SlurmShape | None = None, baseline: int | None = None
) -> Plan:
    """The plan of the module docstring."""
    from ..campaign.preflight import file_bytes as job_file_bytes
    from ..job.limits import params_by_size
    from ..results.sidecar import checkpoint_bytes
    from .calibrate import baseline_of

    base = baseline if baseline is not None else baseline_of(model)
    pts = job.members()  # (dim, L, control value) -> tasks
    busy = slurm.busy_cores() if slurm else 1
    threads = int(job.threads)
    sizes = params_by_size(job)  # one SampleParams per (D, L): the memory and file sizes ask with it
    notes: list[str] = []
    rows: list[Row] = []
    task_secs: list[np.ndarray] = []
    for dim, L in sorted({(d, L) for d, L, _ in pts}):
        xs = sorted(x for d, LL, x in pts if d == dim and LL == L)
        est = memory.estimate_task(sizes[(dim, L)], baseline=base)
        ckpt = checkpoint_bytes(sizes[(dim, L)])
        preds = {}
        by_ens: dict[int, list[float]] = {}
        for x in xs:
            rule = job.member_stop(dim, L, x)
            preds[x] = model.predict(dim, L, x, job.gamma_max, threads, busy,
                                     job.variant, rule, job.precision)
            task_secs.append(np.full(pts[(dim, L, x)], preds[x].seconds))
            e = job.member_ensemble(dim, L, x)
            by_ens.setdefault(id(e), []).append(x)
        row = _row(dim, L, xs, pts, preds, threads, est.peak, ckpt)
        if len(by_ens) > 1:  # stopped and full-curve ensembles differ by orders of magnitude: one line each
            parts = [_row(dim, L, v, pts, preds, threads, est.peak, ckpt) for v in by_ens.values()]
            for part, v in zip(parts, by_ens.values(), strict=True):
                part.stop = job.member_stop(dim, L, v[0])
            row.parts = sorted(parts, key=lambda r: r.x_min)
        rows.append(row)
        notes += [m for m in row.notes if m not in notes]
    counts = {(r.dim, r.L): r.tasks for r in rows}
    file_bytes = job_file_bytes(job, counts)
    for r in rows:  # this L's share: the file's size less that of the file without its rows
        r.file_bytes = file_bytes - job_file_bytes(job, _without(counts, (r.dim, r.L)))
    peak, where = memory.job_peak_bytes([sizes[(r.dim, r.L)] for r in rows], baseline=base)
    workers = slurm.workers if slurm else 1
    largest_ckpt = sorted((r.ckpt_bytes for r in rows), reverse=True)
    ckpt_space = sum(largest_ckpt[:1]) * workers
    plan = Plan(
        job.name,
        job.variant,
        job.gamma_max,
        threads,
        model_source,
        rows,
        sum(r.tasks for r in rows),
        sum(r.core_h for r in rows),
        sum(r.core_h_sigma for r in rows),
        sum(r.core_h_lo for r in rows),
        sum(r.core_h_hi for r in rows),
        file_bytes,
        ckpt_space,
        peak,
        where,
        busy,
        notes,
        task_seconds=np.concatenate(task_secs) if task_secs else np.zeros(0),
        machine_factor={d: dict(v) for d, v in model.meta.get("result_factor", {}).items()
                        if int(d) in {r.dim for r in rows}},
    )
    if slurm is None:
        plan.notes.append("no --slurm: one worker alone on its node (no memory-bandwidth slow-down applied)")
    else:
        plan.slurm = _slurm_section(plan, slurm, model)
    return plan


def _slurm_section(plan: Plan, s: SlurmShape, model: CostModel) -> dict[str, Any]:
    W = s.workers
    d = plan.task_seconds
    wall = makespan(d, W)
    runs = max(1, math.ceil(wall / s.run_s))
    requeues = runs - 1
    elapsed = wall + requeues * (LEAD_S + STARTUP_S + REQUEUE_DELAY_S)
    n_arr = array_size(d, s.run_s)
    P = int(model.slowdown.get("procs", 1))
    out: dict[str, Any] = {
        "ntasks": s.ntasks,
        "cpus_per_task": s.cpus_per_task,
        "time_s": s.time_s,
        "nodes": s.nodes,
        "workers": W,
        "busy_cores_per_node": s.busy_cores(),
        "run_s": s.run_s,
        "campaign": {
            "makespan_s": wall,
            "runs": runs,
            "requeues": requeues,
            "elapsed_s": elapsed,
            "core_h_allocated": elapsed * s.ntasks * s.cpus_per_task / 3600,
        },
        "array": {
            "n": n_arr,
            "largest_shard_s": shard_max(d, n_arr) if n_arr else None,
            "core_h_allocated": (n_arr * s.cpus_per_task * shard_max(d, n_arr) / 3600) if n_arr else None,
        },
        "mem_per_node": plan.mem_peak * min(s.ranks_per_node, W),
    }
    w = plan.warnings
    cvmax = max((r.cv for r in plan.rows), default=0.2)
    for r in plan.rows:
        long = r.sec_max * (1 + 2 * cvmax)
        if long > s.run_s:
            w.append(
                f"D={r.dim} L={r.L}: one sample takes ~{_dur(r.sec_max)} (up to ~{_dur(long)}), more than "
                f"one run of {_dur(s.run_s)} (time - {LEAD_S} s lead - {STARTUP_S} s start-up): each "
                f"sample spans ~{math.ceil(long / s.run_s)} runs, continuing from its checkpoint after "
                "every requeue"
            )
    if requeues > MAX_REQUEUES:
        w.append(
            f"campaign.sbatch would need {requeues} requeues, more than HPCEPM_MAX_REQUEUES={MAX_REQUEUES}: "
            "raise it at submission, or use more ranks or a longer time"
        )
    if n_arr is None:
        w.append(
            "array.sbatch: a single task is longer than one run, so no array size lets every shard "
            "finish without requeues (each element requeues itself; use campaign.sbatch)"
        )
    if s.mem is not None and out["mem_per_node"] > s.mem:
        w.append(
            f"memory: {min(s.ranks_per_node, W)} workers per node x {_size(plan.mem_peak)} = "
            f"{_size(out['mem_per_node'])} per node, more than mem={_size(s.mem)}: fewer ranks per node"
        )
    big = max(plan.rows, key=lambda r: r.ckpt_bytes, default=None)
    if big is not None and max(r.sec_max for r in plan.rows) > CHECKPOINT_EVERY_S:
        rate = W * big.ckpt_bytes / CHECKPOINT_EVERY_S
        w.append(
            f"periodic checkpoints (--checkpoint-every {CHECKPOINT_EVERY_S}): up to {W} x "
            f"{_size(big.ckpt_bytes)} every {CHECKPOINT_EVERY_S} s (~{_size(rate)}/s) to the file system"
        )
    if s.busy_cores() > P:
        w.append(
            f"{s.busy_cores()} busy cores per node, but the calibration measured the memory-bandwidth "
            f"slow-down with only {P} core(s) busy ({model.meta.get('host', '?')}): run "
            "`hpcepm-campaign JOB --plan --calibrate-here` on a compute node to measure that node"
        )
    return out


# ------------------------------------------------------------------------------------------------ output


def _size(b: float) -> str:
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if b >= scale:
            return f"{b / scale:.3g} {unit}"
    return f"{b:.0f} B"


def _dur(s: float) -> str:
    if s < 1:
        return f"{s * 1000:.3g} ms"
    if s < 120:
        return f"{s:.3g} s"
    if s < 7200:
        return f"{s / 60:.3g} min"
    if s < 172800:
        return f"{s / 3600:.3g} h"
    return f"{s / 86400:.3g} d"


def format_plan(p: Plan) -> str:
    """The human-readable plan (README, "Planning a campaign"). Ranges are 2 sigma of the cost model."""
    out = [
        f"plan of job {p.job!r}: {p.tasks} tasks, variant {p.variant}, gamma_max {p.gamma_max:g}, "
        f"threads {p.threads}, {p.busy} busy core(s) per node",
        f"cost model: {p.model_source}",
    ]
    for d, mf in sorted(p.machine_factor.items()):
        out.append(
            f"machine factor D={d}: x{mf['factor']:.3g} (the result files' task times over the calibration's "
            f"prediction, {mf['tasks']} task(s) at L = {', '.join(map(str, mf['L']))}, scatter "
            f"{mf['rms']:.0%} in ln t): the planned times carry it"
        )
    out += [
        f"{'D':>2} {'L':>5} {'R values':>17} {'tasks':>6}  {'s/sample (2-sigma range)':<29} {'spread':>6}  "
        f"{'core-hours (2-sigma range)':<30} {'mem/worker':>10} {'ckpt':>9} {'file':>9}",
    ]
    for r in p.rows:
        rv = f"{r.n_x} in {r.x_min:.3g}..{r.x_max:.3g}"
        sec = f"{_dur(r.sec)} ({_dur(r.sec_lo)}..{_dur(r.sec_hi)})"
        ch = f"{r.core_h:.3g} ({r.core_h_lo:.3g}..{r.core_h_hi:.3g})"
        out.append(
            f"{r.dim:>2} {r.L:>5} {rv:>17} {r.tasks:>6}  {sec:<29} {r.cv:>6.0%}  {ch:<30} "
            f"{_size(r.mem_worker):>10} {_size(r.ckpt_bytes):>9} {_size(r.file_bytes):>9}"
        )
        for q in r.parts:  # the ensembles of this (D, L), each with its own stop rule and cost
            rv = f"{q.n_x} in {q.x_min:.3g}..{q.x_max:.3g}"
            sec = f"{_dur(q.sec)} ({_dur(q.sec_lo)}..{_dur(q.sec_hi)})"
            ch = f"{q.core_h:.3g} ({q.core_h_lo:.3g}..{q.core_h_hi:.3g})"
            out.append(f"{'':>2} {'':>5} {rv:>17} {q.tasks:>6}  {sec:<29} {q.cv:>6.0%}  {ch:<30} "
                       f"stop {q.stop}")
    out.append(
        f"total: {p.core_h:.4g} core-hours ({p.core_h_lo:.3g}..{p.core_h_hi:.3g}, 2 sigma, errors added "
        f"linearly); result file {_size(p.file_bytes)}; checkpoint space {_size(p.ckpt_space)}; peak "
        f"memory per worker {_size(p.mem_peak)} (D={p.mem_peak_shape[0]} L={p.mem_peak_shape[1]}, with "
        "what the caches can keep of the other shapes)"
    )
    if p.slurm:
        s = p.slurm
        c, a = s["campaign"], s["array"]
        out.append(
            f"slurm: {s['ntasks']} ranks x {s['cpus_per_task']} cpus on {s['nodes']} node(s) = "
            f"{s['workers']} workers, {s['busy_cores_per_node']} busy cores per node; one run computes "
            f"{_dur(s['run_s'])}"
        )
        out.append(
            f"  campaign.sbatch: wall {_dur(c['makespan_s'])} of computing = {c['runs']} run(s), "
            f"{c['requeues']} requeue(s), ~{_dur(c['elapsed_s'])} elapsed without queue waits, "
            f"{c['core_h_allocated']:.4g} core-hours allocated"
        )
        if a["n"]:
            out.append(
                f"  array.sbatch: --array=0-{a['n'] - 1} (n = {a['n']}): the largest shard takes "
                f"{_dur(a['largest_shard_s'])}, no requeue; {a['core_h_allocated']:.4g} core-hours allocated"
            )
        else:
            out.append("  array.sbatch: no array size avoids requeues (a task is longer than one run)")
        out.append(f"  memory per node: {_size(s['mem_per_node'])} (peak per worker x workers per node)")
    if p.forecast is not None:
        from .forecast import format_forecast

        out.append(format_forecast(p.forecast))
    for n in p.notes:
        out.append(f"note: {n}")
    for w in p.warnings:
        out.append(f"warning: {w}")
    return "\n".join(out)


def _part_json(q: Row) -> dict[str, Any]:
    return {"values": q.n_x, "x_min": q.x_min, "x_max": q.x_max, "tasks": q.tasks, "stop": q.stop,
            "seconds_per_sample": q.sec, "seconds_per_sample_2sigma_range": [q.sec_lo, q.sec_hi],
            "seconds_per_sample_max": q.sec_max, "core_hours": q.core_h,
            "core_hours_2sigma_range": [q.core_h_lo, q.core_h_hi]}


def plan_json(p: Plan) -> dict[str, Any]:
    return {
        "job": p.job,
        "variant": p.variant,
        "gamma_max": p.gamma_max,
        "threads": p.threads,
        "model_source": p.model_source,
        "machine_factor": p.machine_factor,
        "tasks": p.tasks,
        "busy_cores_per_node": p.busy,
        "rows": [
            {
                "dim": r.dim,
                "L": r.L,
                "values": r.n_x,
                "x_min": r.x_min,
                "x_max": r.x_max,
                "tasks": r.tasks,
                "seconds_per_sample": r.sec,
                "seconds_per_sample_sigma": r.sec_sigma,
                "seconds_per_sample_2sigma_range": [r.sec_lo, r.sec_hi],
                "seconds_per_sample_max": r.sec_max,
                "sample_spread": r.cv,
                "core_hours": r.core_h,
                "core_hours_sigma": r.core_h_sigma,
                "core_hours_2sigma_range": [r.core_h_lo, r.core_h_hi],
                "memory_per_worker_bytes": r.mem_worker,
                "result_file_bytes": r.file_bytes,
                "checkpoint_bytes": r.ckpt_bytes,
                "notes": r.notes,
                "ensembles": [_part_json(q) for q in r.parts],
            }
            for r in p.rows
        ],
        "totals": {
            "core_hours": p.core_h,
            "core_hours_sigma": p.core_h_sigma,
            "core_hours_2sigma_range": [p.core_h_lo, p.core_h_hi],
            "result_file_bytes": p.file_bytes,
            "checkpoint_space_bytes": p.ckpt_space,
            "peak_memory_per_worker_bytes": p.mem_peak,
            "peak_memory_shape": list(p.mem_peak_shape),
        },
        "slurm": p.slurm,
        "notes": p.notes,
        "warnings": p.warnings,
        **({"forecast": _forecast_json(p.forecast)} if p.forecast is not None else {}),
    }


def _forecast_json(fc: Any) -> dict[str, Any]:
    from .forecast import forecast_json

    return forecast_json(fc)
