"""Writing a job file: the model part of a job with an explicit list of (D, L, value) -> samples.

Each (dim, L, samples) group becomes one ensemble with an explicit R (or M) list, values written with
repr() so that they read back as the same floats (hence the same task keys and seeds); `output` is made
relative to the new file's directory, so the new job points at the same result file.
"""

from __future__ import annotations

import os
from pathlib import Path


def member_ensemble(job, dim: int, L: int, v: float):
    """The ensemble member (dim, L, v) belongs to: the one listing v, or for a value the job does not list
    (added by --refine) the one with the job's nearest value at the same (dim, L); None if (dim, L) has
    none. It gives the member's stop rule and, for random thresholds, its fixed R."""
    rt = job.variant == "random_thresholds"
    near = [(abs(float(x) - v), i) for i, e in enumerate(job.ensembles) if e.dim == dim and L in e.L
            for x in (e.M if rt else e.R)]
    return job.ensembles[min(near)[1]] if near else None


def member_stop(job, dim: int, L: int, v: float) -> str:
    """The stop rule of member (dim, L, v): its ensemble's (member_ensemble), else the job's default."""
    e = member_ensemble(job, dim, L, v)
    return e.stop if e is not None else job.stop


def job_yaml(job, members: dict[tuple[int, int, float], int], header: str, out_path: Path) -> str:
    """The YAML text of `job`'s model part with these members ((dim, L, value) -> samples), grouped by
    (dim, L, samples, stop rule, fixed R of random thresholds) into ensembles of explicit value lists,
    output relative to out_path's directory; each member keeps its ensemble's stop rule and R
    (member_ensemble)."""
    import json

    rt = job.variant == "random_thresholds"
    vname = "M" if rt else "R"
    rel = os.path.relpath(job.output, out_path.resolve().parent)
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [
        f"name: {job.name}",
        f"variant: {job.variant}",
        f"seed: {job.seed}",
        f"gamma_max: {job.gamma_max!r}",
        f"dgamma: {job.dgamma!r}",
        f"threads: {job.threads}",
        f"output: {json.dumps(rel)}",
    ]
    if job.snapshots:
        lines.append(f"snapshots: [{', '.join(repr(s) for s in job.snapshots)}]")
    if job.avalanches:
        lines.append("avalanches: true")
    if job.max_avalanche_steps is not None:
        lines.append(f"max_avalanche_steps: {job.max_avalanche_steps}")
    if job.precision != "float64":
        lines.append(f"precision: {job.precision}")
    lines.append(f"stop: {job.stop}")
    lines.append("ensembles:")
    groups: dict[tuple[int, int, int, str, float], list[float]] = {}
    for (dim, L, v), n in members.items():
        e = member_ensemble(job, dim, L, float(v))
        stop = e.stop if e is not None else job.stop
        # random thresholds: each ensemble has its own fixed R, which a member keeps
        R = float((e if e is not None else job.ensembles[0]).R[0]) if rt else 0.0
        groups.setdefault((dim, L, n, stop, R), []).append(v)
    for (dim, L, n, stop, R), vals in sorted(groups.items()):
        lines.append(f"  - dim: {dim}")
        lines.append(f"    L: {L}")
        if rt:
            lines.append(f"    R: {R!r}")
        lines.append(f"    {vname}: [{', '.join(repr(float(v)) for v in sorted(vals))}]")
        lines.append(f"    samples: {n}")
        if stop != job.stop:
            lines.append(f"    stop: {stop}")
    return "\n".join(lines) + "\n"


def job_members(job) -> dict[tuple[int, int, float], int]:
    rt = job.variant == "random_thresholds"
    out: dict[tuple[int, int, float], int] = {}
    for e in job.ensembles:
        for L in e.L:
            for v in e.M if rt else e.R:
                out[(e.dim, L, float(v))] = e.samples[L]
    return out
