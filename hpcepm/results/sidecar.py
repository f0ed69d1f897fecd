"""The files next to a result file: checkpoints of interrupted tasks, avalanche lists, the campaign lock.

    <output>.ckpt/<key_str>.npz        engine save_state() of a checkpointed task, plus its model hash and
                                       key (a checkpoint that does not match both is ignored); removed
                                       once the task is done
    <output>.avalanches/<key_str>.npy  AVALANCHE_DTYPE records of a done task (a job that asks for them),
                                       written before the row's status
    <output>.lock                      exclusive flock of the campaign writing <output>

Why beside the file and not in it: the result file's layout is fixed at creation (layout.py: its size
never changes afterwards), while these have sizes known only when a task stops or ends. Each is written
through a temporary and a rename (hpcepm.tools.files.atomic_write), so it exists whole or not at all; a
failed write raises StorageFault (hpcepm.tools.storage) and removes its temporary; a temporary left by a
killed process is removed by the next campaign on the file (remove_stale_temporaries, under the lock).

Sizes (upper estimates, before the task runs; the pre-flight, hpcepm.campaign.preflight, and the planner
ask here; each pinned by a test of the same name in tests/test_faults.py against real files):

    checkpoint size     the engine's saved state, array by array (hpcepm.model.memory.state_arrays:
                        2 item N + the draw blocks + 4 N (S + 1) + ...; the lazy path's lazy_* arrays),
                        plus NPZ_ENTRY_BYTES for each of at most CKPT_ENTRIES entries (+ LAZY_CKPT_ENTRIES
                        on the lazy path; zip local and central headers, the .npy header)
    avalanche list      NPY_HEADER + AVALANCHE_DTYPE.itemsize (40 B) x the records of a task, at most
                        hpcepm.model.memory.avalanche_bound(N, gamma_max); 0 when the job keeps none

Why here and not in layout.py: layout.py sizes the result file (HDF5, built whole in memory); these are
the files this module writes (np.savez / np.save), whose overheads belong next to the writer.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any, BinaryIO

import numpy as np

from ..model.sample import AVALANCHE_DTYPE
from ..tools.files import atomic_write, stale_temporaries
from ..tools.storage import guard
from . import provenance
from .schema import StoreError, key_str

log = logging.getLogger("hpcepm.store")

_RESERVED = "_hpcepm_"
NPZ_ENTRY_BYTES = 400  # zip local header + central record (zip64 extras), the .npy header: ~300 measured
CKPT_ENTRIES = 48  # save_state's entries (42 today) and the two reserved ones, with room to spare
LAZY_CKPT_ENTRIES = 32  # the lazy path's lazy_* entries on top (23 today: lazyfield.LazyField.get_state)
NPY_HEADER = 128  # the .npy header of np.save (magic, version, dict, padding to 64 bytes)


def lock_output(output: str | Path) -> IO[str]:
    """Take an exclusive advisory lock on <output>.lock for this process's lifetime (one campaign per
    output file: two would race on creation and extension). Returns the open lock file (keep it).

    StoreError if another process holds it, or if the lock file cannot be created (read-only folder,
    permission denied, no inode left: nothing has been written then). Where the file system has no
    flock (ENOLCK, EOPNOTSUPP, ENOSYS: NFS without a lock manager, Lustre mounted without flock), one
    warning is logged and the run goes on unlocked. The holder's line in the file is only informative:
    a full disk that refuses it leaves the lock held and the file empty. The .lock file is left in place
    on purpose (unlinking a lock file races with a process about to take it).
    """
    import fcntl

    path = Path(str(output) + ".lock")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(path, "a+")  # noqa: SIM115 - held open for the lifetime of the run
    except OSError as exc:
        raise StoreError(f"output {output}: cannot create its lock file {path}: {_why(exc)}") from None
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        fh.seek(0)
        holder = fh.read().strip() or "another process"
        fh.close()
        raise StoreError(f"output {output}: in use by another campaign ({holder}); "
                         f"wait for it to finish or stop it (lock: {path})") from exc
    except OSError as exc:
        log.warning("the file system of %s has no flock (%s): running without the lock; make sure no "
                    "other campaign writes %s", path, _why(exc), output)
        return fh
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {provenance.host()} since {provenance.utc_now()}\n")
        fh.flush()
    except OSError as exc:  # full disk: the lock holds without its text
        log.debug("lock %s: holder line not written (%s)", path, exc)
    return fh


def _why(exc: OSError) -> str:
    return f"[Errno {exc.errno}] {exc.strerror}" if exc.errno is not None else str(exc)


def ckpt_dir(output: str | Path) -> Path:
    return Path(str(output) + ".ckpt")


def avalanche_dir(output: str | Path) -> Path:
    return Path(str(output) + ".avalanches")


def checkpoint_path(output: str | Path, key: Sequence[Any] | str) -> Path:
    """<output>.ckpt/<key_str>.npz; `key` a task key or its key string."""
    return ckpt_dir(output) / f"{key if isinstance(key, str) else key_str(key)}.npz"


def avalanche_path(output: str | Path, key: Sequence[Any] | str) -> Path:
    """<output>.avalanches/<key_str>.npy; `key` a task key or its key string."""
    return avalanche_dir(output) / f"{key if isinstance(key, str) else key_str(key)}.npy"


def _through_file(write: Callable[[BinaryIO], None]) -> Callable[[Path], None]:
    """A path writer from a file-object writer: np.save/np.savez given a path append .npy/.npz to it."""
    def by_path(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            write(fh)

    return by_path


def save_checkpoint(output: str | Path, key: Sequence[Any], state: dict[str, np.ndarray],
                    model_hash: str) -> Path:
    """Store an engine state as <output>.ckpt/<key_str>.npz (temp + rename); returns its path."""
    bad = [k for k in state if k.startswith(_RESERVED)]
    if bad:
        raise ValueError(f"state: reserved key(s) {bad}")
    path = checkpoint_path(output, key)
    payload = dict(state)
    payload[_RESERVED + "model_hash"] = np.array(model_hash)
    payload[_RESERVED + "key"] = np.array(key_str(key))
    with guard("write", path, f"checkpoint of {key_str(key)}"):
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, _through_file(lambda fh: np.savez(fh, **payload)))
    return path


def load_checkpoint(output: str | Path, key: Sequence[Any], model_hash: str) -> dict[str, np.ndarray] | None:
    """The saved engine state of a task, or None if there is none or it belongs to another model/task."""
    path = checkpoint_path(output, key)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            state = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        log.warning("ignoring unreadable checkpoint %s: %s", path, exc)
        return None
    saved_hash = str(state.pop(_RESERVED + "model_hash", ""))
    saved_key = str(state.pop(_RESERVED + "key", ""))
    if saved_hash != model_hash or saved_key != key_str(key):
        log.warning("ignoring checkpoint %s: written for another model or task", path)
        return None
    return state


def remove_checkpoint(output: str | Path, key: Sequence[Any]) -> None:
    """Remove a task's checkpoint (StorageFault if the file system refuses)."""
    path = checkpoint_path(output, key)
    with guard("remove", path, f"checkpoint of {key_str(key)}"):
        path.unlink(missing_ok=True)


def remove_stale_temporaries(output: str | Path) -> list[Path]:
    """Remove the temporaries that killed writers left in the checkpoint and avalanche folders; returns
    them. Only under the campaign's lock (a live writer's temporary would go too)."""
    gone = []
    for folder in (ckpt_dir(output), avalanche_dir(output)):
        for tmp in stale_temporaries(folder):
            with guard("remove", tmp, "temporary left by an interrupted run"):
                tmp.unlink(missing_ok=True)
            gone.append(tmp)
    return gone


def checkpoint_keys(output: str | Path) -> set[str]:
    """key_str of every checkpoint file present (not validated)."""
    d = ckpt_dir(output)
    return {p.name[: -len(".npz")] for p in d.glob("*.npz")} if d.is_dir() else set()


def save_avalanches(output: str | Path, key: Sequence[Any], records: np.ndarray) -> Path:
    """Store a done task's avalanche list as <output>.avalanches/<key_str>.npy (temp + rename)."""
    path = avalanche_path(output, key)
    arr = np.asarray(records, dtype=AVALANCHE_DTYPE)
    with guard("write", path, f"avalanche list of {key_str(key)}"):
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, _through_file(lambda fh: np.save(fh, arr, allow_pickle=False)))
    return path


def checkpoint_bytes(params: Any) -> int:
    """Upper estimate of one task's checkpoint file for `params` (a SampleParams; module docstring)."""
    from ..model.memory import state_arrays

    arrays = state_arrays(params)
    entries = CKPT_ENTRIES + (LAZY_CKPT_ENTRIES if any(a.part == "lazy" for a in arrays) else 0)
    return sum(a.nbytes for a in arrays) + entries * NPZ_ENTRY_BYTES


def avalanche_bytes(params: Any) -> int:
    """Upper estimate of one task's avalanche list file (0 when the job keeps none; module docstring)."""
    if not params.avalanches:
        return 0
    from ..model.memory import avalanche_bound

    return NPY_HEADER + AVALANCHE_DTYPE.itemsize * avalanche_bound(int(params.N), params.gamma_max)


def read_avalanches(output: str | Path, key: Sequence[Any]) -> np.ndarray:
    """The avalanche list of a done task (AVALANCHE_DTYPE records); FileNotFoundError if absent."""
    return np.load(avalanche_path(output, key), allow_pickle=False)


__all__ = [
    "lock_output", "ckpt_dir", "avalanche_dir", "checkpoint_path", "avalanche_path", "save_checkpoint",
    "load_checkpoint", "remove_checkpoint", "remove_stale_temporaries", "checkpoint_keys", "save_avalanches",
    "read_avalanches", "checkpoint_bytes", "avalanche_bytes",
]
