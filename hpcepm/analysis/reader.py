"""Read hpcepm result files (docs/FORMAT.md; the format is hpcepm/results/schema.py's) in serial mode.

Several files of one job (same root attribute `job_hash`) combine into one `CampaignData`: rows are keyed by
task key string (schema.key_str: exact, and M = NaN, "no M", never breaks the match); a key done in any
file counts once (the first file that has it done), and a key in several files keeps its most advanced
status (schema.PROGRESS). Only rows with status done carry data; every other row is kept for the counts
of incomplete points. Every declared output column (hpcepm/model/outputs.py: obs/, and the per-task values
of tasks/ such as the counters and residuals) is read, as its `read_as` dtype, into `CampaignData.columns`; a
column declared after a file was written reads as its fill. How each row ran is kept too (the planner
calibrates with it): `rank` and `host` (the run columns schema.RANK, schema.HOST; their fills where a file
lacks them) and `threads` (FFTW threads: the root attribute since 0.2, the 0.1 column tasks/threads
before, else 1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import h5py
import numpy as np
import yaml

from ..errors import InputError
from ..model import precisions, variants
from ..results import schema
from ..results.schema import DONE, FAILED, PROGRESS


class ResultFileError(InputError):
    """A file that cannot be analysed (not an hpcepm result, newer version, mixed jobs, broken layout)."""


@dataclass
class Snapshot:
    """Per-site plastic-event counts of the done tasks of one (dim, L): counts[row, s] has shape (L,)*dim."""

    dim: int
    L: int
    gamma: np.ndarray
    rows: np.ndarray  # indices into the CampaignData's task arrays
    counts: np.ndarray  # (len(rows), S) + (L,)*dim


@dataclass
class CampaignData:
    """All tasks of one job, combined over files. Arrays have one entry per distinct task key."""

    paths: list[str]
    job_hash: str
    job_name: str
    variant: str
    gamma: np.ndarray
    dim: np.ndarray
    L: np.ndarray
    R: np.ndarray
    M: np.ndarray
    sample: np.ndarray
    status: np.ndarray
    cpu_s: np.ndarray
    wall_s: np.ndarray
    dn_max: np.ndarray
    dsig_max: np.ndarray
    gamma_at_dn_max: np.ndarray
    gamma_at_dsig_max: np.ndarray
    sigma: np.ndarray
    n: np.ndarray
    # how each row ran (module docstring); empty in a CampaignData built by hand
    rank: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    host: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=schema.HOST.dtype))
    threads: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    columns: dict[str, np.ndarray] = field(default_factory=dict)  # every declared output column, by name
    snapshots: list[Snapshot] = field(default_factory=list)
    duplicates: int = 0
    warnings: list[str] = field(default_factory=list)
    precision: str = precisions.DEFAULT  # the job's (its `precision` key, in the file's job_yaml)

    @property
    def done(self) -> np.ndarray:
        return self.status == DONE


# tasks/* read for the analysis (name, dtype given); CampaignData.columns has every declared output column.
_TASK_FIELDS = {**{c.name: ("f8" if c.dtype.startswith("f") else "i8") for c in schema.KEY_COLUMNS},
                schema.STATUS.name: "i8", "cpu_s": "f8", "wall_s": "f8"}
_DATA_FIELDS = {f.name for f in fields(CampaignData)}
# How a row ran (run columns: a file may lack them, then they read as their fill); dtype as read.
_RUN_FIELDS = {c.name: (c, "i8" if c.dtype.startswith("i") else c.dtype) for c in (schema.RANK, schema.HOST)}


def _output_columns() -> list[schema.Column]:
    """Every declared output column (obs/ and the per-task values in tasks/: counters, residuals)."""
    return list(schema.output_columns())


def _attr_str(attrs: h5py.AttributeManager, name: str, path: str) -> str:
    if name not in attrs:
        raise ResultFileError(f"{path}: root attribute {name!r} is missing")
    return schema.attr_str(attrs[name])


def _open(path: str) -> h5py.File:
    if not Path(path).is_file():
        raise ResultFileError(f"{path}: no such file")
    try:
        return schema.open_ro(path)
    except OSError as e:
        raise ResultFileError(f"{path}: not an HDF5 file, so not an hpcepm result file ({e})") from None


def _job_precision(attrs: h5py.AttributeManager) -> str:
    """The precision its job ran in: the `precision` key of the job YAML the file keeps (float64, the
    default, where the key or the YAML is absent: a file of hpcepm 0.1 had no other)."""
    if "job_yaml" not in attrs:
        return precisions.DEFAULT
    try:
        doc = yaml.safe_load(schema.attr_str(attrs["job_yaml"]))
    except yaml.YAMLError:
        return precisions.DEFAULT
    return str(doc.get("precision", precisions.DEFAULT)) if isinstance(doc, dict) else precisions.DEFAULT


def _read_one(path: str) -> dict:
    with _open(path) as f:
        schema.check_format(f, path, ResultFileError)
        out: dict = {
            "job_hash": _attr_str(f.attrs, "job_hash", path),
            "job_name": _attr_str(f.attrs, "job_name", path) if "job_name" in f.attrs else "",
            "variant": _attr_str(f.attrs, "variant", path) if "variant" in f.attrs else variants.LEGACY,
            "precision": _job_precision(f.attrs),
        }
        try:
            out["gamma"] = np.asarray(f["grid/gamma"][...], dtype=np.float64)
            # Status before any row data: a writer sets a row's status last, so every row read as done
            # here has its data in the file when it is read below (safe on a file being written).
            out["status"] = np.asarray(f[schema.STATUS.path][...])
            for name in _TASK_FIELDS:
                if name != schema.STATUS.name:
                    out[name] = np.asarray(f["tasks/" + name][...])
            T, K1 = out["status"].shape[0], out["gamma"].size
            for name, (c, dt) in _RUN_FIELDS.items():
                out[name] = (np.asarray(f[c.path][...], dtype=dt) if c.path in f
                             else np.full(T, c.fill, dtype=dt))
            out["threads"] = (np.asarray(f[schema.THREADS_V0_1.path][...], dtype=np.int64)
                              if schema.THREADS_V0_1.path in f
                              else np.full(T, int(f.attrs.get("threads", 1)), dtype=np.int64))
            for c in _output_columns():
                shape = (T,) if c.kind == "scalar" else (T, K1)
                if c.path in f or c.required:
                    out[c.name] = np.asarray(f[c.path][...], dtype=c.output.read_as)
                else:  # declared after this file was written
                    out[c.name] = np.full(shape, c.fill, dtype=c.output.read_as)
                if out[c.name].shape != shape:
                    msg = f"{path}: dataset {c.path} has shape {out[c.name].shape}, expected {shape} (T, K+1)"
                    raise ResultFileError(msg)
        except KeyError as e:
            raise ResultFileError(f"{path}: broken result file, dataset missing ({e})") from None
        for name in (*_TASK_FIELDS, *_RUN_FIELDS):
            if out[name].shape[:1] != (T,):
                msg = f"{path}: dataset {name} has {out[name].shape[:1]} rows, tasks/status has {T}"
                raise ResultFileError(msg)
        out["snapshots"] = []
        out["warnings"] = []
        if "snapshots" in f:
            _read_snapshots(f["snapshots"], path, out)
    return out


def _read_snapshots(g: h5py.Group, path: str, out: dict) -> None:
    """Append (dim, L, gamma, rows, counts) per counts_D{d}_L{L} dataset; only done rows, at most 4 (figures).

    FORMAT.md names the task indices `rows`; read as an attribute of the counts dataset, or as a sibling
    dataset rows_D{d}_L{L} or counts_D{d}_L{L}_rows. Counts (T_DL, S, L^D) are reshaped to (T_DL, S) + (L,)*D.
    """
    sg = np.asarray(g["gamma"][...], dtype=np.float64) if "gamma" in g else np.zeros(0)
    status = out["status"]
    for name in sorted(g):
        if not name.startswith("counts_D") or name.endswith("_rows"):
            continue
        try:
            d_s, L_s = name[len("counts_D"):].split("_L")
            d, L = int(d_s), int(L_s)
            ds = g[name]
            if "rows" in ds.attrs:
                rows = np.asarray(ds.attrs["rows"])
            elif f"rows_D{d}_L{L}" in g:
                rows = np.asarray(g[f"rows_D{d}_L{L}"][...])
            else:
                rows = np.asarray(g[name + "_rows"][...])
            rows = rows.astype(np.int64).ravel()
            ok = np.flatnonzero((rows >= 0) & (rows < status.size))
            ok = ok[status[rows[ok]] == DONE][:4]
            empty = np.zeros((0, sg.size, L**d))
            counts = np.stack([np.asarray(ds[int(i)]) for i in ok]) if ok.size else empty
            counts = counts.reshape((ok.size, sg.size) + (L,) * d)
        except (KeyError, ValueError, TypeError) as e:
            out["warnings"].append(f"{path}: snapshot dataset {name} unreadable ({e}), skipped")
            continue
        out["snapshots"].append((d, L, sg, rows[ok], counts))


def read_results(paths: Sequence[str | Path]) -> CampaignData:
    """Read and combine result files of one job. Raises ResultFileError with a message naming the file."""
    if not paths:
        raise ResultFileError("no result file given")
    files = [(str(p), _read_one(str(p))) for p in paths]
    p0, f0 = files[0]
    for p, f in files[1:]:
        if f["job_hash"] != f0["job_hash"]:
            raise ResultFileError(
                f"{p}: job_hash {f['job_hash'][:12]}... differs from {p0} ({f0['job_hash'][:12]}...): "
                "files of different jobs cannot be combined"
            )
        if f["gamma"].shape != f0["gamma"].shape or not np.array_equal(f["gamma"], f0["gamma"]):
            raise ResultFileError(f"{p}: strain grid differs from {p0}: files cannot be combined")
    index: dict[str, int] = {}
    src: list[tuple[int, int]] = []  # (file, row) providing each combined task
    duplicates = 0
    for fi, (_, f) in enumerate(files):
        keys = [c.name for c in schema.KEY_COLUMNS]
        for i, k in enumerate(schema.key_str(row) for row in zip(*(f[n] for n in keys), strict=True)):
            j = index.get(k)
            if j is None:
                index[k] = len(src)
                src.append((fi, i))
                continue
            ofi, oi = src[j]
            old, new = int(files[ofi][1]["status"][oi]), int(f["status"][i])
            if new == DONE and old == DONE:
                duplicates += 1
            elif PROGRESS.get(new, 0) > PROGRESS.get(old, 0):
                src[j] = (fi, i)
    T = len(src)
    src_file = np.array([fi for fi, _ in src], dtype=np.int64)
    src_row = np.array([i for _, i in src], dtype=np.int64)

    def gather(name: str, dtype) -> np.ndarray:
        out = np.empty((T,) + f0[name].shape[1:], dtype=dtype)
        for fi, (_, f) in enumerate(files):
            sel = src_file == fi
            out[sel] = np.asarray(f[name], dtype=dtype)[src_row[sel]]
        return out

    columns = {c.name: gather(c.name, c.output.read_as) for c in _output_columns()}
    c = CampaignData(
        paths=[p for p, _ in files], job_hash=f0["job_hash"], job_name=f0["job_name"], variant=f0["variant"],
        precision=f0["precision"], gamma=f0["gamma"],
        **{name: gather(name, dt) for name, dt in _TASK_FIELDS.items()},
        **{name: gather(name, dt) for name, (_, dt) in _RUN_FIELDS.items()}, threads=gather("threads", "i8"),
        **{name: v for name, v in columns.items() if name in _DATA_FIELDS and name not in _TASK_FIELDS},
        columns=columns,
        duplicates=duplicates,
    )
    for _, f in files:
        c.warnings.extend(f.get("warnings", []))
    bad = c.done & ~(np.isfinite(c.dn_max) & np.isfinite(c.dsig_max))
    if bad.any():
        c.warnings.append(f"{int(bad.sum())} row(s) marked done have NaN maxima: counted as incomplete")
        c.status = np.where(bad, FAILED, c.status)
    src_pos = {s: j for j, s in enumerate(src)}
    for fi, (_, f) in enumerate(files):
        for d, L, sg, rows, counts in f["snapshots"]:
            mapped = np.array([src_pos.get((fi, int(r)), -1) for r in rows], dtype=np.int64)
            keep = mapped >= 0
            if keep.any() and not any(s.dim == d and s.L == L for s in c.snapshots):
                c.snapshots.append(Snapshot(d, L, sg, mapped[keep], counts[keep]))
    return c
