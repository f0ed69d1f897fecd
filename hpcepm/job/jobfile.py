"""YAML job files: schema, defaults, validation (README.md "Job files" is the user reference).

A job is validated completely before anything runs; every failure is a `JobError` (a ValueError) whose
message starts with the key path, e.g. ``ensembles[1].R.step: must be > 0, got -0.1``.

Conventions (each pinned by a test of the same name in tests/test_job.py):

    R grid {start, stop, step}    R_k = start + k step,  k = 0 .. floor((stop - start) / step + 1e-9),
                                  in decimal arithmetic on the numbers as written, so 0.3 + 4 * 0.1 is 0.7
    output                        a relative path is taken relative to the job file's directory
                                  (parse_job: relative to base_dir); default <name>.h5
    model hash                    sha256 hex of the canonical JSON (sorted keys, no spaces) of
                                  {schema, variant, seed, gamma_max, dgamma, precision, snapshots,
                                  avalanches, max_avalanche_steps}: what changes an existing task's result,
                                  not the task list (nor `threads`: every thread count gives the same bits)
    legacy hashes                 hpcepm 0.1 hashed {schema, variant, seed, gamma_max, dgamma, threads,
                                  snapshots, avalanches, max_avalanche_steps} (no precision: float64);
                                  Job.accepts_hash(h) takes h == model_hash() or the 0.1 hash of the same
                                  float64 model with any threads = 1 .. LEGACY_MAX_THREADS
    threads override              HPCEPM_THREADS (environment), when set, replaces `threads` in load_job /
                                  parse_job; Job.with_threads(n) does it in code
    memory per worker             model.memory.worker_bytes(params): the arrays held while a task runs
                                  plus the largest transient (setup, checkpoint, resume, result), array
                                  by array in the job's precision (model/memory.py's docstring)

    variant revision              the declared variant's revision (hpcepm.model.variants) joins the
                                  model part as "variant_revision" when > 0, so a file written before a
                                  change of that variant's results is refused, not mixed
    engine path                   when any lattice (dim, L) of the job runs the lazy engine path
                                  (hpcepm.model.paths.chooses_lazy(dim, L, precision)), the model part
                                  gains "engine_path": paths.identity() | {"lazy_min_L": {"2": .., "3": ..}}
                                  (the path's bits and the switch that says which lattices run it), so a
                                  file written by the eager path at those sizes is refused, not mixed; a
                                  job whose lattices all stay eager keeps its hash. Not the lattice list:
                                  a pilot and the job it feeds (jobs/paper-2d-pilot.yaml, paper-2d.yaml)
                                  share the hash while both have a lazy lattice. Adding a first lazy
                                  lattice to an all-eager job changes the hash (another output file);
                                  --refine still reads the all-eager file (Job.same_dynamics_hashes)
    yield warning                 gamma_max < gamma_y(x_min): the measured yield strain of the variant at
                                  the most brittle axis value of each dimension (smallest R, largest M);
                                  also when the analysis' plateau window (the last 20% of the grid)
                                  starts before it: 0.8 gamma_max < gamma_y(x_min). Job.warnings, and a
                                  JobWarning (Python warnings) when the job is parsed
    default gamma_max             DEFAULT_GAMMA_MAX = 2.0: the measured mean yield strains are <= 0.86
                                  for R >= 0.05 (2D L = 64, 3D L = 16; 1 as R -> 0), single samples up to
                                  1.39 (3D, R = 0.8), so the plateau window [1.6, 2] lies past yielding

    stop rule                     `stop` (job-wide default, or per ensemble): gamma_max or dn_final
                                  (hpcepm.model.stops). Not in the model hash: it never changes
                                  Delta n_max or its strain, and each done row records the rule it ran
                                  with (obs/stop), so reopening a file whose done rows of a point ran
                                  with another rule is refused (hpcepm.results.schema.inspect), and a
                                  point not run yet may change its rule. A stopped sample cannot be
                                  extended to full curves later (its state past gamma_stop was never
                                  computed): give the full-curve ensembles their own R values, or
                                  their own output file

Why gamma_max is job-wide only: a per-ensemble gamma_max would change existing tasks' results without
changing the model hash (which must not depend on the task list), so a resumed file could mix rows run to
different strains. One strain grid per file (docs/FORMAT.md).

The parts with a job of their own live beside this module, which keeps the Job and the parsing of the
top-level keys (every name below stays importable from here): errors.py (JobError, JobWarning),
yaml_loader.py (strict YAML), values.py (value checks, grid expansion), ensemble.py (one `ensembles`
entry), hashes.py (model and 0.1 hashes), memory_check.py, yield_check.py.
"""


from __future__ import annotations

import difflib
import json
import os
import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..model import paths, precisions, stops, variants
from ..model.sample import DEFAULT_GAMMA_MAX, SampleParams, precision_refusal
from . import writer
from .ensemble import ENSEMBLE_KEYS, Ensemble, parse_ensemble, parse_stop, sample_params
from .errors import JobError, JobWarning
from .hashes import LEGACY_MAX_THREADS, legacy_hashes, model_sha
from .memory_check import check_memory, memory_per_worker, physical_memory
from .tasks import Task, make_task, seed_key
from .values import GRID_KEYS, as_int, as_number, check_keys, describe, expand_grid
from .yaml_loader import load_yaml
from .yield_check import PLATEAU_FRACTION, yield_warnings

__all__ = [
    "ENSEMBLE_KEYS", "GRID_KEYS", "JOB_KEYS", "LEGACY_MAX_THREADS", "PLATEAU_FRACTION", "SCHEMA_VERSION",
    "THREADS_ENV", "Ensemble", "Job", "JobError", "JobWarning", "accepted_hashes", "expand_grid", "load_job",
    "memory_per_worker", "parse_job", "physical_memory", "yield_warnings",
]  # fmt: skip

SCHEMA_VERSION = 1
THREADS_ENV = "HPCEPM_THREADS"

JOB_KEYS = (
    "name", "variant", "seed", "gamma_max", "dgamma", "threads", "precision", "output",
    "snapshots", "avalanches", "max_avalanche_steps", "stop", "ensembles",
)  # fmt: skip
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class Job:
    """A validated job. `text` is the YAML as read; `output` is absolute.

    tasks(): every task, sorted by key (dim, L, R, M, sample): a deterministic order that depends on
    the set of tasks only, not on how the file lists them.
    """

    name: str
    variant: str
    seed: int
    gamma_max: float
    dgamma: float
    threads: int
    output: Path
    text: str
    snapshots: tuple[float, ...]
    avalanches: bool
    max_avalanche_steps: int | None
    ensembles: tuple[Ensemble, ...]
    source: str | None = None
    warnings: tuple[str, ...] = field(default=(), compare=False)
    precision: str = precisions.DEFAULT
    stop: str = stops.DEFAULT  # the job-level default of the ensembles' stop rule
    _tasks: list[Task] = field(default_factory=list, init=False, repr=False, compare=False)

    def model(self) -> dict[str, Any]:
        """The canonical model part: everything that changes an existing task's result."""
        revision = variants.get(self.variant).revision
        extra: dict[str, Any] = {"variant_revision": revision} if revision else {}
        if any(paths.chooses_lazy(e.dim, L, self.precision) for e in self.ensembles for L in e.L):
            switch = {"lazy_min_L": {str(d): n for d, n in sorted(paths.LAZY_MIN_L.items())}}
            extra["engine_path"] = paths.identity() | switch
        return extra | {
            "schema": SCHEMA_VERSION,
            "variant": self.variant,
            "seed": self.seed,
            "gamma_max": self.gamma_max,
            "dgamma": self.dgamma,
            "precision": self.precision,
            "snapshots": list(self.snapshots),
            "avalanches": self.avalanches,
            "max_avalanche_steps": self.max_avalanche_steps,
        }

    def model_hash(self) -> str:
        """sha256 hex of json.dumps(model(), sort_keys=True, separators=(',', ':'))."""
        return model_sha(self.model())

    def same_dynamics_hashes(self) -> frozenset[str]:
        """The hashes of result files whose rows have this model's dynamics, for reading them (--refine):
        model_hash() and, for a job with an engine_path entry, the hash without it (the eager path: the
        same triggers, counters and Delta n_max, other last bits). Never for writing into a file."""
        model = self.model()
        model.pop("engine_path", None)
        return frozenset({self.model_hash(), model_sha(model)})

    def legacy_hashes(self) -> frozenset[str]:
        """The hashes hpcepm 0.1 gave this model: its dict had `threads` and no `precision` (float64),
        one hash per thread count 1 .. LEGACY_MAX_THREADS. Empty for float32 (0.1 had none)."""
        if self.precision != precisions.LEGACY:
            return frozenset()
        return legacy_hashes(json.dumps(self.model(), sort_keys=True))

    def accepts_hash(self, h: str) -> bool:
        """Whether a result file or checkpoint recorded with model hash `h` belongs to this model: the
        current hash, or a 0.1 hash of the same float64 model (any threads)."""
        return h == self.model_hash() or h in self.legacy_hashes()

    def with_threads(self, threads: int) -> Job:
        """This job with another thread count (not part of the model: same hash, same results)."""
        threads = as_int("threads", threads, minimum=1)
        return replace(self, threads=threads)

    def canonical(self) -> dict[str, Any]:
        """The whole job with defaults filled in and grids expanded (JSON-serializable)."""
        return {
            "name": self.name,
            "output": str(self.output),
            "model": self.model(),
            "ensembles": [e.canonical() for e in self.ensembles],
        }

    def params(self, dim: int, L: int, value: float, R: float | None = None,
               stop: str | None = None) -> SampleParams:
        """The SampleParams of one ensemble member: value = the control parameter (R, or M for a variant
        scanning M, whose fixed R is then given); stop: its ensemble's rule (default the job's)."""
        rt = variants.get(self.variant).uses_M
        return SampleParams(
            dim=dim, L=L, R=float(R if rt else value), variant=self.variant, M=float(value) if rt else None,
            gamma_max=self.gamma_max, dgamma=self.dgamma, threads=self.threads, precision=self.precision,
            snapshots=self.snapshots, avalanches=self.avalanches,
            max_avalanche_steps=self.max_avalanche_steps, stop=self.stop if stop is None else stop,
        )  # fmt: skip

    def tasks(self) -> list[Task]:
        """Every task of the job, sorted by (dim, L, R, M, sample). Built once, then copied."""
        if not self._tasks:
            self._tasks.extend(_build_tasks(self))
        return list(self._tasks)

    def members(self) -> dict[tuple[int, int, float], int]:
        """(dim, L, value) -> samples of every ensemble member (hpcepm.job.writer, "members")."""
        return writer.members(self)

    def member_ensemble(self, dim: int, L: int, value: float) -> Ensemble | None:
        """The ensemble member (dim, L, value) belongs to, or would belong to if added (writer)."""
        return writer.member_ensemble(self, dim, L, value)

    def member_stop(self, dim: int, L: int, value: float) -> str:
        """The stop rule of member (dim, L, value): its member ensemble's, else the job's default."""
        return writer.member_stop(self, dim, L, value)

    def to_yaml(self, path: str | os.PathLike, header: str = "") -> str:
        """This job's YAML text as a file at `path`, which load_job(path) reads back to an equal Job
        (hpcepm.job.writer, "to_yaml round trip"); `header` becomes leading comments."""
        return writer.to_yaml(self, path, header)

    def with_members(self, members: dict[tuple[int, int, float], int], path: str | os.PathLike,
                     header: str = "") -> Job:
        """This job's model part with exactly these members ((dim, L, value) -> samples; each keeping its
        member ensemble's stop rule and fixed R), built and validated in memory as the job file at `path`:
        its `text` is to_yaml(path, header), its source `path`, and load_job(path) of that text gives an
        equal Job. JobError as load_job would raise it."""
        job = replace(self, ensembles=writer.ensembles_of(self, members), source=str(path), text="")
        job = replace(job, text=writer.to_yaml(job, path, header))
        return _finish(job)

    @property
    def n_tasks(self) -> int:
        """len(tasks()), without building them."""
        return sum(len(e.values) * e.samples[L] for e in self.ensembles for L in e.L)


def load_job(path: str | os.PathLike) -> Job:
    """Read and validate a job file; relative paths inside it are relative to its directory."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise JobError("", f"job file not found: {str(p)!r}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise JobError("", f"cannot read job file {str(p)!r}: {e}") from None
    return parse_job(text, p.resolve().parent, source=str(p), default_name=p.stem)


def parse_job(
    text: str, base_dir: str | os.PathLike, *, source: str | None = None, default_name: str | None = None
) -> Job:
    """Parse and validate job YAML `text`; a relative output is resolved against `base_dir`.

    `source` prefixes error messages (the file name); `default_name` is the name used when the job has
    none (load_job passes the file stem).
    """
    try:
        return _parse(text, Path(base_dir), source, default_name)
    except JobError as e:
        if e.source is None and source is not None:
            raise JobError(e.key, e.problem, source) from None
        raise


# ---------------------------------------------------------------- the job


def _parse(text: str, base_dir: Path, source: str | None, default_name: str | None) -> Job:
    if not isinstance(text, str):
        raise JobError("", f"job text must be a string, got {describe(text)}")
    data = load_yaml(text)
    if data is None:
        raise JobError("", "the job is empty")
    check_keys("", data, JOB_KEYS, "the job")

    name = data.get("name", default_name)
    if name is None:
        raise JobError("name", "missing (and no file name to default to)")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise JobError("name", f"must be a word of letters, digits, '.', '_', '-', got {name!r}")
    variant = data.get("variant", variants.DEFAULT)
    decl = variants.find(variant)
    if decl is None:
        valid = variants.names()
        close = difflib.get_close_matches(str(variant), valid, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise JobError("variant", f"must be one of {', '.join(valid)}, got {variant!r}{hint}")
    if "seed" not in data:
        raise JobError("seed", "missing: every job needs its own integer seed (>= 0)")
    seed = as_int("seed", data["seed"], minimum=0)
    if seed >= 2**63:
        raise JobError("seed", f"must be < 2**63 (it is stored as a 64-bit integer), got {seed}")
    gamma_max = as_number("gamma_max", data.get("gamma_max", DEFAULT_GAMMA_MAX))
    dgamma = as_number("dgamma", data.get("dgamma", 0.01))
    threads = as_int("threads", data.get("threads", 1))
    env_threads = os.environ.get(THREADS_ENV, "").strip()
    if env_threads:
        try:
            threads = as_int(THREADS_ENV, int(env_threads), minimum=1)
        except ValueError:
            raise JobError(THREADS_ENV, f"must be an integer >= 1, got {env_threads!r}") from None
    precision = data.get("precision", precisions.DEFAULT)
    if precisions.find(precision) is None:
        raise JobError("precision", f"must be one of {', '.join(precisions.NAMES)}, got {precision!r}")
    snaps_raw = data.get("snapshots", [])
    if not isinstance(snaps_raw, list):
        raise JobError("snapshots", f"expected a list of strains, got {describe(snaps_raw)}")
    snapshots = tuple(as_number(f"snapshots[{j}]", s) for j, s in enumerate(snaps_raw))
    avalanches = data.get("avalanches", False)
    if not isinstance(avalanches, bool):
        raise JobError("avalanches", f"expected true or false, got {describe(avalanches)}")
    stop = parse_stop("stop", data.get("stop", stops.DEFAULT))
    mas = data.get("max_avalanche_steps")
    max_avalanche_steps = None if mas is None else as_int("max_avalanche_steps", mas)
    output = data.get("output", f"{name}.h5")
    if not isinstance(output, str) or not output.strip():
        raise JobError("output", f"expected a file path, got {describe(output)}")
    out = Path(os.path.expanduser(output))
    out = Path(os.path.normpath(out if out.is_absolute() else Path(base_dir).resolve() / out))
    if out.is_dir():
        raise JobError("output", f"{str(out)!r} is a directory; give a file path such as {name}.h5")

    # Model values are checked by SampleParams itself, on a probe lattice, so the rules live in one place.
    probe = {"dim": 2, "L": 4, "R": decl.fixed_R or 0.5, "M": 1.0 if decl.uses_M else None}
    sample_params(
        {}, variant=variant, gamma_max=gamma_max, dgamma=dgamma, threads=threads, precision=precision,
        snapshots=snapshots, avalanches=avalanches, max_avalanche_steps=max_avalanche_steps, **probe,
    )  # fmt: skip

    if "ensembles" not in data:
        raise JobError("ensembles", "missing: a job needs at least one ensemble (dim, L, R, samples)")
    ens_raw = data["ensembles"]
    if not isinstance(ens_raw, list) or not ens_raw:
        raise JobError("ensembles", f"expected a non-empty list of ensembles, got {describe(ens_raw)}")
    ensembles = tuple(parse_ensemble(f"ensembles[{i}]", e, variant, stop) for i, e in enumerate(ens_raw))
    job = Job(
        name=name, variant=variant, seed=seed, gamma_max=gamma_max, dgamma=dgamma, threads=threads,
        output=out, text=text, snapshots=snapshots, avalanches=avalanches,
        max_avalanche_steps=max_avalanche_steps, ensembles=ensembles, source=source, precision=precision,
        stop=stop,
    )  # fmt: skip
    return _finish(job)


def _finish(job: Job) -> Job:
    """The checks across ensembles (precision limits, members, memory) and the yield warnings, for a job
    parsed from a file and for one built in memory (Job.with_members) alike."""
    for i, e in enumerate(job.ensembles):
        for L in e.L:
            why = precision_refusal(e.dim, L, job.precision)
            if why:
                raise JobError(f"ensembles[{i}].L", f"{why} (job key precision: {job.precision})")
    _check_members(job)
    check_memory(job)
    found = yield_warnings(job)
    if found:
        object.__setattr__(job, "warnings", tuple(found))
        where = f"{job.source}: " if job.source else ""
        for w in found:
            warnings.warn(f"{where}{w}", JobWarning, stacklevel=4)
    return job


def _members(e: Ensemble) -> list[tuple[int, float]]:
    return [(L, v) for L in e.L for v in e.values]


def _check_members(job: Job) -> None:
    """No task twice; no two distinct tasks sharing a seed (values closer than 1e-9 would)."""
    rt = variants.get(job.variant).uses_M
    by_key: dict[tuple, int] = {}
    by_seed: dict[tuple, tuple[int, tuple]] = {}
    for i, e in enumerate(job.ensembles):
        for L, v in _members(e):
            R = e.R[0] if rt else v
            key = (e.dim, L, R, v if rt else None)
            desc = f"dim={e.dim}, L={L}, R={R!r}" + (f", M={v!r}" if rt else "")
            if key in by_key:
                raise JobError(
                    f"ensembles[{i}]",
                    f"duplicate tasks: ({desc}, samples 0..) are also in ensembles[{by_key[key]}]; "
                    "list each (dim, L, R) once and raise its samples instead",
                )
            by_key[key] = i
            sk = seed_key(job.variant, e.dim, L, v, 0)[:4]
            if sk in by_seed:
                j, other = by_seed[sk]
                why = f"tasks of {job.variant} are seeded by M, not R" if rt else "R values within 1e-9"
                raise JobError(
                    f"ensembles[{i}].{'M' if rt else 'R'}",
                    f"({desc}) would share its seeds with {other} of ensembles[{j}] ({why})",
                )
            by_seed[sk] = (i, key)


def accepted_hashes(yaml_text: str) -> frozenset[str]:
    """Every job_hash a result file or checkpoint of the job `yaml_text` may carry: its model hash and the
    hpcepm 0.1 hashes of the same model (Job.accepts_hash). JobError if the text is not a valid job."""
    job = parse_job(yaml_text, Path(os.sep), source="job_yaml")
    return frozenset({job.model_hash()}) | job.legacy_hashes()


def _build_tasks(job: Job) -> list[Task]:
    rt = variants.get(job.variant).uses_M
    tasks = []
    for e in job.ensembles:
        for L in e.L:
            for v in e.values:
                p = job.params(e.dim, L, v, R=e.R[0], stop=e.stop)
                tasks.extend(make_task(p, job.seed, s) for s in range(e.samples[L]))
    tasks.sort(key=lambda t: (t.key[0], t.key[1], t.key[2], t.key[3] if rt else 0.0, t.key[4]))
    return tasks
