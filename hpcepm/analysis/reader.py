"""Read hpcepm result files (docs/FORMAT.md, format "hpcepm-results" version 1) in serial mode.

Several files of one job (same root attribute `job_hash`) combine into one `Campaign`: rows are keyed by
task key (dim, L, R, M, sample); a key done in any file counts once (the first file that has it done).
Only rows with status == 1 (done) carry data; every other row is kept for the counts of incomplete points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

FORMAT_NAME = "hpcepm-results"
SUPPORTED_VERSION = 1
STATUS_PENDING, STATUS_DONE, STATUS_FAILED, STATUS_CHECKPOINTED = 0, 1, 2, 3
# A key seen in several files keeps its most advanced status: done > checkpointed > failed > pending.
_STATUS_RANK = {STATUS_PENDING: 0, STATUS_FAILED: 1, STATUS_CHECKPOINTED: 2, STATUS_DONE: 3}


class ResultFileError(ValueError):
    """A file that cannot be analysed (not an hpcepm result, newer version, mixed jobs, broken layout)."""


@dataclass
class Snapshot:
    """Per-site plastic-event counts of the done tasks of one (dim, L): counts[row, s] has shape (L,)*dim."""

    dim: int
    L: int
    gamma: np.ndarray
    rows: np.ndarray  # indices into the Campaign's task arrays
    counts: np.ndarray  # (len(rows), S) + (L,)*dim


@dataclass
class Campaign:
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
    snapshots: list[Snapshot] = field(default_factory=list)
    duplicates: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def done(self) -> np.ndarray:
        return self.status == STATUS_DONE


_TASK_FIELDS = ("dim", "L", "R", "M", "sample", "status", "cpu_s", "wall_s")
_OBS_FIELDS = ("dn_max", "dsig_max", "gamma_at_dn_max", "gamma_at_dsig_max")


def _attr_str(attrs: h5py.AttributeManager, name: str, path: str) -> str:
    if name not in attrs:
        raise ResultFileError(f"{path}: root attribute {name!r} is missing")
    v = attrs[name]
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    return str(v)


def _open(path: str) -> h5py.File:
    p = Path(path)
    if not p.is_file():
        raise ResultFileError(f"{path}: no such file")
    try:
        # A running campaign may hold the file open for writing: do not take HDF5's file lock.
        return h5py.File(p, "r", locking=False)
    except (TypeError, ValueError):  # h5py or HDF5 too old for the locking argument
        pass
    except OSError as e:
        raise ResultFileError(f"{path}: not an HDF5 file, so not an hpcepm result file ({e})") from None
    try:
        return h5py.File(p, "r")
    except OSError as e:
        raise ResultFileError(f"{path}: not an HDF5 file, so not an hpcepm result file ({e})") from None


def _read_one(path: str) -> dict:
    with _open(path) as f:
        fmt = f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode("utf-8", "replace")
        if fmt != FORMAT_NAME:
            raise ResultFileError(
                f"{path}: not an hpcepm result file "
                f"(root attribute format is {fmt!r}, expected {FORMAT_NAME!r})"
            )
        try:
            version = int(f.attrs["format_version"])
        except (KeyError, TypeError, ValueError):
            msg = f"{path}: root attribute 'format_version' is missing or not an integer"
            raise ResultFileError(msg) from None
        if version > SUPPORTED_VERSION:
            raise ResultFileError(
                f"{path}: format_version {version} is newer than this hpcepm reads ({SUPPORTED_VERSION}); "
                "upgrade hpcepm"
            )
        if version < 1:
            raise ResultFileError(f"{path}: format_version {version} is not a valid version")
        out: dict = {
            "job_hash": _attr_str(f.attrs, "job_hash", path),
            "job_name": _attr_str(f.attrs, "job_name", path) if "job_name" in f.attrs else "",
            "variant": _attr_str(f.attrs, "variant", path) if "variant" in f.attrs else "standard",
        }
        try:
            out["gamma"] = np.asarray(f["grid/gamma"][...], dtype=np.float64)
            # Status before any row data: a writer sets a row's status last, so every row read as done
            # here has its data in the file when it is read below (safe on a file being written).
            out["status"] = np.asarray(f["tasks/status"][...])
            for name in _TASK_FIELDS:
                if name == "status":
                    continue
                out[name] = np.asarray(f["tasks/" + name][...])
            for name in _OBS_FIELDS:
                out[name] = np.asarray(f["obs/" + name][...], dtype=np.float64)
            out["sigma"] = np.asarray(f["obs/sigma"][...], dtype=np.float64)
            out["n"] = np.asarray(f["obs/n"][...], dtype=np.float64)
        except KeyError as e:
            raise ResultFileError(f"{path}: broken result file, dataset missing ({e})") from None
        T = out["status"].shape[0]
        for name in (*_TASK_FIELDS, *_OBS_FIELDS, "sigma", "n"):
            if out[name].shape[:1] != (T,):
                msg = f"{path}: dataset {name} has {out[name].shape[:1]} rows, tasks/status has {T}"
                raise ResultFileError(msg)
        if out["sigma"].shape != (T, out["gamma"].size) or out["n"].shape != (T, out["gamma"].size):
            msg = f"{path}: obs/sigma and obs/n must have shape (T, K+1) = ({T}, {out['gamma'].size})"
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
            ok = ok[status[rows[ok]] == STATUS_DONE][:4]
            empty = np.zeros((0, sg.size, L**d))
            counts = np.stack([np.asarray(ds[int(i)]) for i in ok]) if ok.size else empty
            counts = counts.reshape((ok.size, sg.size) + (L,) * d)
        except (KeyError, ValueError, TypeError) as e:
            out["warnings"].append(f"{path}: snapshot dataset {name} unreadable ({e}), skipped")
            continue
        out["snapshots"].append((d, L, sg, rows[ok], counts))


def _key(d: dict, i: int) -> tuple:
    M = float(d["M"][i])
    M_key = None if math.isnan(M) else M
    return (int(d["dim"][i]), int(d["L"][i]), float(d["R"][i]), M_key, int(d["sample"][i]))


def read_results(paths: Sequence[str | Path]) -> Campaign:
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
    index: dict[tuple, int] = {}
    src: list[tuple[int, int]] = []  # (file, row) providing each combined task
    duplicates = 0
    for fi, (_, f) in enumerate(files):
        for i in range(f["status"].shape[0]):
            k = _key(f, i)
            j = index.get(k)
            if j is None:
                index[k] = len(src)
                src.append((fi, i))
                continue
            ofi, oi = src[j]
            old, new = int(files[ofi][1]["status"][oi]), int(f["status"][i])
            if new == STATUS_DONE and old == STATUS_DONE:
                duplicates += 1
            elif _STATUS_RANK.get(new, 0) > _STATUS_RANK.get(old, 0):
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

    c = Campaign(
        paths=[p for p, _ in files], job_hash=f0["job_hash"], job_name=f0["job_name"], variant=f0["variant"],
        gamma=f0["gamma"], dim=gather("dim", np.int64), L=gather("L", np.int64), R=gather("R", np.float64),
        M=gather("M", np.float64), sample=gather("sample", np.int64), status=gather("status", np.int64),
        cpu_s=gather("cpu_s", np.float64), wall_s=gather("wall_s", np.float64),
        dn_max=gather("dn_max", np.float64), dsig_max=gather("dsig_max", np.float64),
        gamma_at_dn_max=gather("gamma_at_dn_max", np.float64),
        gamma_at_dsig_max=gather("gamma_at_dsig_max", np.float64),
        sigma=gather("sigma", np.float64), n=gather("n", np.float64), duplicates=duplicates,
    )
    for _, f in files:
        c.warnings.extend(f.get("warnings", []))
    bad = c.done & ~(np.isfinite(c.dn_max) & np.isfinite(c.dsig_max))
    if bad.any():
        c.warnings.append(f"{int(bad.sum())} row(s) marked done have NaN maxima: counted as incomplete")
        c.status = np.where(bad, STATUS_FAILED, c.status)
    src_pos = {s: j for j, s in enumerate(src)}
    for fi, (_, f) in enumerate(files):
        for d, L, sg, rows, counts in f["snapshots"]:
            mapped = np.array([src_pos.get((fi, int(r)), -1) for r in rows], dtype=np.int64)
            keep = mapped >= 0
            if keep.any() and not any(s.dim == d and s.L == L for s in c.snapshots):
                c.snapshots.append(Snapshot(d, L, sg, mapped[keep], counts[keep]))
    return c
