"""A job's own YAML (Job.to_yaml) and a job with an explicit member list (Job.with_members).

Conventions (each pinned by a test of the same name in tests/test_jobwrite.py):

    members             (dim, L, value) -> samples of every ensemble member, value = the control
                        parameter (Ensemble.values: R, or M for a variant whose control is M)
    member ensemble     the ensemble of member (dim, L, v): the one listing v at (dim, L), else (a value
                        the job does not list, e.g. one --refine adds) the one with the nearest value at
                        (dim, L); None if no ensemble has (dim, L). It gives the member its stop rule and,
                        for control M, its fixed R
    with_members        one ensemble per (dim, L, samples, stop rule, fixed R), values sorted, each member
                        keeping its member ensemble's stop rule and fixed R (the job's first ensemble's
                        for a (dim, L) the job lacks), the job's default stop rule otherwise
    to_yaml round trip  load_job(path) of the text to_yaml(path) wrote equals the Job: floats written by
                        repr() (read back as the same floats, so the same task keys and seeds), `output`
                        relative to path's folder (the same result file), every model key written
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..model import variants
from .ensemble import Ensemble, parse_ensemble

if TYPE_CHECKING:
    from .jobfile import Job

Member = tuple[int, int, float]


def members(job: Job) -> dict[Member, int]:
    """(dim, L, value) -> samples (module docstring)."""
    return {(e.dim, L, float(v)): e.samples[L] for e in job.ensembles for L in e.L for v in e.values}


def member_ensemble(job: Job, dim: int, L: int, v: float) -> Ensemble | None:
    """The member ensemble of (dim, L, v) (module docstring)."""
    near = [(abs(float(x) - v), i) for i, e in enumerate(job.ensembles) if e.dim == dim and L in e.L
            for x in e.values]
    return job.ensembles[min(near)[1]] if near else None


def member_stop(job: Job, dim: int, L: int, v: float) -> str:
    """The stop rule of member (dim, L, v): its member ensemble's, else the job's default."""
    e = member_ensemble(job, dim, L, v)
    return e.stop if e is not None else job.stop


def ensembles_of(job: Job, new_members: Mapping[Member, int]) -> tuple[Ensemble, ...]:
    """The ensembles of `job` with these members (module docstring, with_members), validated as a job file's
    entries are (parse_ensemble on the same mapping a file would give)."""
    uses_M = variants.get(job.variant).uses_M
    groups: dict[tuple[int, int, int, str, float], list[float]] = {}
    for (dim, L, v), n in new_members.items():
        e = member_ensemble(job, dim, L, float(v))
        stop = e.stop if e is not None else job.stop
        R = float((e if e is not None else job.ensembles[0]).R[0]) if uses_M else 0.0
        groups.setdefault((int(dim), int(L), int(n), stop, R), []).append(float(v))
    out = []
    for i, ((dim, L, n, stop, R), vals) in enumerate(sorted(groups.items())):
        entry: dict[str, Any] = {"dim": dim, "L": L, "samples": n, "stop": stop}
        if uses_M:
            entry |= {"R": R, "M": sorted(vals)}
        else:
            entry["R"] = sorted(vals)
        out.append(parse_ensemble(f"ensembles[{i}]", entry, job.variant, job.stop))
    return tuple(out)


def _num(v: float) -> str:
    """A float as YAML that reads back as the same float (repr is the shortest exact form)."""
    return repr(float(v))


def _ensemble_yaml(e: Ensemble, uses_M: bool, job_stop: str) -> list[str]:
    L = f"[{', '.join(map(str, e.L))}]" if len(e.L) > 1 else str(e.L[0])
    counts = {e.samples[x] for x in e.L}
    samples = (str(counts.pop()) if len(counts) == 1
               else "{" + ", ".join(f"{x}: {e.samples[x]}" for x in e.L) + "}")
    lines = [f"  - dim: {e.dim}", f"    L: {L}"]
    if uses_M:
        lines.append(f"    R: {_num(e.R[0])}")
        lines.append(f"    M: [{', '.join(_num(v) for v in e.values)}]")
    else:
        lines.append(f"    R: [{', '.join(_num(v) for v in e.values)}]")
    lines.append(f"    samples: {samples}")
    if e.stop != job_stop:
        lines.append(f"    stop: {e.stop}")
    return lines


def to_yaml(job: Job, path: str | os.PathLike, header: str = "") -> str:
    """The YAML text of `job` as a file at `path` (module docstring, to_yaml round trip); `header` becomes
    leading comment lines."""
    uses_M = variants.get(job.variant).uses_M
    rel = os.path.relpath(job.output, Path(path).resolve().parent)
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [
        f"name: {job.name}",
        f"variant: {job.variant}",
        f"seed: {job.seed}",
        f"gamma_max: {_num(job.gamma_max)}",
        f"dgamma: {_num(job.dgamma)}",
        f"threads: {job.threads}",
        f"precision: {job.precision}",
        f"output: {json.dumps(rel)}",
        f"snapshots: [{', '.join(_num(s) for s in job.snapshots)}]",
        f"avalanches: {'true' if job.avalanches else 'false'}",
    ]
    if job.max_avalanche_steps is not None:
        lines.append(f"max_avalanche_steps: {job.max_avalanche_steps}")
    lines.append(f"stop: {job.stop}")
    lines.append("ensembles:")
    for e in job.ensembles:
        lines += _ensemble_yaml(e, uses_M, job.stop)
    return "\n".join(lines) + "\n"
