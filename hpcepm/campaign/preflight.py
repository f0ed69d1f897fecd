"""Before a campaign starts (rank 0, nothing written): can the output be written, and does the run fit?

`check_output_path(output)`: a clear refusal (ValueError, exit 2) for an output below a regular file, in
a read-only or unwritable folder, or an existing output this user may not read and write.

`need_new` / `need_existing` add up what the run will write on the output's file system (the per-file
estimates are hpcepm.results.layout's and hpcepm.results.sidecar's, each file beside the result file
rounded to whole blocks by hpcepm.job.limits.blocks):

    result file      layout.file_bytes of the job (or of the extended file, written as a copy)
    checkpoints      sidecar.checkpoint_bytes, one per running task (the workers, at most the tasks
                     left) of the largest lattice
    avalanche lists  sidecar.avalanche_bytes, one per task left, when the job keeps them (snapshots are
                     inside the result file)
    inodes           one per file, plus the lock, the folders and a temporary

and `check_space(output, need)` refuses (ValueError, exit 2) when the free space or the free inodes of
that file system (statvfs: what this user may use) are short, with the numbers. The estimate cannot see
quotas that statvfs does not report, nor other writers filling the disk later: a write that fails
anyway is a storage fault (exit 4) that loses no finished row. ``hpcepm-campaign --skip-space-check``
skips check_space (for file systems whose statvfs is wrong).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..job import limits
from ..results import layout, schema, sidecar
from ..tools.storage import existing_dir, human, space


@dataclass
class Need:
    """What a run writes: parts (what, bytes, inodes)."""

    parts: list[tuple[str, int, int]] = field(default_factory=list)

    def add(self, what: str, nbytes: int, inodes: int) -> None:
        if nbytes or inodes:
            self.parts.append((what, int(nbytes), int(inodes)))

    @property
    def bytes(self) -> int:
        return sum(b for _, b, _ in self.parts)

    @property
    def inodes(self) -> int:
        return sum(n for _, _, n in self.parts)

    def describe(self) -> str:
        return ", ".join(f"{what} {human(b)}" for what, b, _ in self.parts if b)


def check_output_path(output: Path) -> None:
    """ValueError naming the problem if `output` cannot be created or written by this user."""
    try:
        d = existing_dir(output.parent)
    except ValueError as exc:
        raise ValueError(f"output {output}: cannot be created: {exc}") from None
    if space(d).read_only:
        raise ValueError(f"output {output}: the file system of {d} is read-only")
    if not os.access(d, os.W_OK | os.X_OK):
        raise ValueError(f"output {output}: permission denied: directory {d} is not writable by this user")
    if output.exists():
        if not output.is_file():
            raise ValueError(f"output {output}: exists and is not a regular file")
        if not os.access(output, os.R_OK | os.W_OK):
            st = output.stat()
            raise ValueError(f"output {output}: permission denied: this user may not read and write it "
                             f"(owner uid {st.st_uid}, mode {st.st_mode & 0o777:04o})")


def _running(workers: int, left: int) -> int:
    return max(0, min(workers, left))


def _side_files(need: Need, params: Mapping[tuple[int, int], object], left: Mapping[tuple[int, int], int],
                workers: int) -> None:
    todo = sum(left.values())
    if not todo:
        return
    sizes = [k for k, n in left.items() if n]
    ckpt = {k: limits.blocks(sidecar.checkpoint_bytes(params[k])) for k in sizes}
    running = _running(workers, todo)
    need.add(f"checkpoints of {running} running task(s)", running * max(ckpt.values()), running + 2)
    aval = sum(n * limits.blocks(sidecar.avalanche_bytes(params[k])) for k, n in left.items()
               if params[k].avalanches)
    if aval:
        need.add(f"avalanche lists of {todo} task(s)", aval, todo + 1)


def need_new(job, counts: Mapping[tuple[int, int], int], workers: int) -> Need:
    """What a run that creates the result file of `counts` tasks per (D, L) writes."""
    need = Need()
    need.add("result file", file_bytes(job, counts), 3)  # file, its temporary, the lock
    _side_files(need, limits.params_by_size(job), counts, workers)
    return need


def need_existing(job, output: Path, tasks: Sequence, new: Sequence[int], workers: int) -> Need:
    """What a run on the existing `output` writes: an extended copy if `tasks` has new ones, and the side
    files of the tasks not done."""
    with schema.open_ro(output) as f:
        status = f[schema.STATUS.path][:].tolist()
        done = {k for k, st in zip(schema.file_keys(f), status, strict=True) if st == schema.DONE}
        sizes = list(zip(f["tasks/dim"][:].tolist(), f["tasks/L"][:].tolist(), strict=True))
        rewrite = not layout.updated_is_fixed(f)  # written before this layout: rewritten once
    left: dict[tuple[int, int], int] = {}
    for t in tasks:
        if t.key_str not in done:
            k = (int(t.params.dim), int(t.params.L))
            left[k] = left.get(k, 0) + 1
    need = Need()
    if new:
        rows = layout.counts_of([tasks[i] for i in new])
        for k in sizes:
            rows[k] = rows.get(k, 0) + 1
        need.add("extended result file", file_bytes(job, rows), 2)
    elif rewrite:
        need.add("rewritten result file", os.path.getsize(output), 2)
    _side_files(need, limits.params_by_size(job), left, workers)
    return need


def file_bytes(job, counts: Mapping[tuple[int, int], int]) -> int:
    K1 = int(round(float(job.gamma_max) / float(job.dgamma))) + 1
    return layout.file_bytes(counts, K1, len(job.snapshots), len(job.text.encode()))


def check_space(output: Path, need: Need) -> None:
    """ValueError with the numbers if the output's file system lacks the space or inodes of `need`."""
    s = space(output.parent)
    short_bytes = need.bytes > s.free_bytes
    short_inodes = s.free_inodes is not None and need.inodes > s.free_inodes
    if not (short_bytes or short_inodes):
        return
    have = f"{human(s.free_bytes)}" + (f" and {s.free_inodes:,} inodes" if s.free_inodes is not None else "")
    raise ValueError(
        f"output {output}: not enough room on the file system of {s.path}: this run needs about "
        f"{human(need.bytes)} ({need.describe()}) and {need.inodes:,} inodes, it has {have} free; free "
        "some space or choose another output (--skip-space-check runs anyway)")


__all__ = ["Need", "check_output_path", "need_new", "need_existing", "file_bytes", "check_space"]
