"""Reading a result file back in serial, without MPI: what ``hpcepm-campaign --status FILE`` prints
(`summary`, `format_summary`), and whole tables (`read_table`, `rows_done`) for tests and scripts.

Every function opens the file read-only without the HDF5 lock (schema.open_ro), so it works on a file a
running campaign is writing; a row counts as done only once its status says so (status is written last).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model import stops
from .schema import DONE, STATUS, STATUS_NAMES, attr_str, check_format, file_keys, open_ro, stop_codes
from .sidecar import checkpoint_keys

# The --status columns, in print order.
# stopped: done rows that ended before gamma_max by their stop rule (hpcepm.model.stops), counted in done too.
SUMMARY_COLUMNS = ("total", "done", "stopped", "pending", "checkpointed", "failed", "ckpt_files")


@dataclass
class Summary:
    """Counts of a result file per (D, L): rows[(D, L)] = {status name: n, 'ckpt_files': n, 'total': n}."""

    path: str
    job_name: str
    job_hash: str
    created: str
    updated: str
    rows: dict[tuple[int, int], dict[str, int]]
    hosts: list[str]

    @property
    def total(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for c in self.rows.values():
            for k, v in c.items():
                out[k] = out.get(k, 0) + v
        return out


def summary(path: str | Path) -> Summary:
    """Per (D, L) the counts of each status, and of the checkpoint files of tasks not done.

    StoreError if the file is not a result file, OSError if it is not HDF5."""
    with open_ro(path) as f:
        check_format(f, path)
        t = f["tasks"]
        dim, L, status = t["dim"][:], t["L"][:], t[STATUS.name][:]
        hosts = sorted({h.decode() for h in t["host"][:] if h})
        keys = file_keys(f)
        early = stops.ended_early(stop_codes(f))
        info = tuple(attr_str(f.attrs.get(k, "")) for k in ("job_name", "job_hash", "created", "updated"))
    ck = checkpoint_keys(path)
    rows: dict[tuple[int, int], dict[str, int]] = {}
    for d, l_, s, k, e in zip(dim, L, status, keys, early, strict=True):
        c = rows.setdefault((int(d), int(l_)), {"total": 0, **{n: 0 for n in STATUS_NAMES.values()},
                                                "stopped": 0, "ckpt_files": 0})
        c["total"] += 1
        c["stopped"] += int(e and int(s) == DONE)
        c[STATUS_NAMES.get(int(s), "pending")] += 1
        c["ckpt_files"] += int(k in ck and int(s) != DONE)
    return Summary(str(path), *info, rows=dict(sorted(rows.items())), hosts=hosts)


def format_summary(s: Summary) -> str:
    """The --status text: a header line, one line per (D, L), a total line, the hosts."""
    lines = [f"{s.path}: job {s.job_name!r} hash {s.job_hash[:12]} created {s.created} updated {s.updated}",
             f"{'D':>2} {'L':>6} " + " ".join(f"{c:>12}" for c in SUMMARY_COLUMNS)]
    for (d, l_), c in s.rows.items():
        lines.append(f"{d:>2} {l_:>6} " + " ".join(f"{c[k]:>12}" for k in SUMMARY_COLUMNS))
    tot = s.total
    lines.append(f"{'all':>9} " + " ".join(f"{tot.get(k, 0):>12}" for k in SUMMARY_COLUMNS))
    if s.hosts:
        lines.append("hosts: " + ", ".join(s.hosts))
    return "\n".join(lines)


def read_table(path: str | Path, done_only: bool = False) -> dict[str, np.ndarray]:
    """Every tasks/* and obs/* dataset as arrays ('tasks/L', 'obs/sigma', ...) plus 'grid/gamma'.

    done_only: keep only rows with status done.
    """
    with open_ro(path) as f:
        check_format(f, path)
        out = {"grid/gamma": f["grid/gamma"][:]}
        for group in ("tasks", "obs"):
            for name, ds in f[group].items():
                out[f"{group}/{name}"] = ds[...]
    if done_only:
        keep = out[STATUS.path] == DONE
        out = {k: (v if k == "grid/gamma" else v[keep]) for k, v in out.items()}
    return out


def rows_done(path: str | Path) -> np.ndarray:
    """Indices of the rows with status done."""
    with open_ro(path) as f:
        check_format(f, path)
        return np.nonzero(f[STATUS.path][:] == DONE)[0]


__all__ = ["Summary", "summary", "format_summary", "read_table", "rows_done", "SUMMARY_COLUMNS"]
