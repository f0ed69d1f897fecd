"""Run a command-line module with failures injected at one system call, for tests/test_storage_injected.py:

    python -m fault_inject hpcepm.cli.campaign JOB.yaml ...     (tests/ on PYTHONPATH; also under mpirun)

The module runs unchanged (runpy, as `python -m MODULE` would); before it starts, os.pwrite, os.write and
os.fsync are wrapped so that the calls chosen by the rules in $HPCEPM_INJECT fail as the kernel would
fail them (OSError with the errno and no file name), write fewer bytes than asked (a short write, which
POSIX allows and a caller must continue), or stop the process. Everything else about the run is real:
the processes, mpirun, MPI, the file system, HDF5 and the bytes on disk.

$HPCEPM_INJECT is a JSON list of rules; each rule has

    call    "pwrite", "write" or "fsync"
    path    a regex searched in the path of the call's file descriptor (/proc/self/fd/N)
    do      "ENOSPC", "EIO" (raise that OSError), "short" (write half the bytes, at least one), "stop"
            (make the call, then create the file `marker`, holding this process's pid, and SIGSTOP this
            process: a test signals, reads or inspects it at that named point and sends SIGCONT; fsync
            too, so that a stop at an atomic_write's fsync finds its temporary complete, not yet renamed)
    span    [lo, hi] (pwrite only): only calls whose byte range overlaps [lo, hi)
    skip    matching calls let through untouched before the rule acts (default 0)
    times   how many times the rule acts (default: every matching call after `skip`)
    rank    act only in the process of this MPI rank (OMPI_COMM_WORLD_RANK, PMI_RANK; 0 without mpirun)
    wait    a path: before acting, wait until it exists (at most 120 s), so that one rank's fault can be
            made to follow another rank's event without depending on timing
    until   a path: once it exists the rule no longer acts (nor counts calls), so that a test that has
            seen what it waited for lets the rest of the run through

The first rule that matches a call decides it. $HPCEPM_INJECT_LOG, when set, is a file each act appends
one line to: `rank call do path offset nbytes`. $HPCEPM_INJECT_SET, a JSON object {"module.NAME": value},
sets module constants before the run (as tests/test_threads.py's fixtures do in-process), e.g. a shorter
scheduler.FAULT_GRACE_S, so that a test of the grace does not wait the production 20 s.
"""

from __future__ import annotations

import errno
import json
import os
import re
import runpy
import signal
import sys
import time

_real = {"pwrite": os.pwrite, "write": os.write, "fsync": os.fsync}
_ERRNO = {"ENOSPC": errno.ENOSPC, "EIO": errno.EIO}


def _rank() -> int:
    for name in ("OMPI_COMM_WORLD_RANK", "PMI_RANK"):
        if name in os.environ:
            return int(os.environ[name])
    return 0


class Rule:
    def __init__(self, spec: dict):
        unknown = set(spec) - {"call", "path", "do", "span", "skip", "times", "rank", "wait", "marker",
                               "until"}
        if unknown or spec["call"] not in _real or spec["do"] not in (*_ERRNO, "short", "stop"):
            raise ValueError(f"bad injection rule {spec}")
        self.call, self.do = spec["call"], spec["do"]
        self.path = re.compile(spec.get("path", ""))
        self.span = spec.get("span")
        self.skip, self.times = int(spec.get("skip", 0)), spec.get("times")
        self.rank, self.wait, self.marker = spec.get("rank"), spec.get("wait"), spec.get("marker")
        self.until = spec.get("until")
        self.seen = self.acted = 0

    def wants(self, call: str, path: str, offset: int | None, nbytes: int) -> bool:
        if call != self.call or self.rank not in (None, _rank()) or not self.path.search(path):
            return False
        if self.until is not None and os.path.exists(self.until):
            return False
        if self.span is not None and not (offset < self.span[1] and offset + nbytes > self.span[0]):
            return False
        self.seen += 1
        if self.seen <= self.skip or (self.times is not None and self.acted >= self.times):
            return False
        self.acted += 1
        return True


RULES = [Rule(s) for s in json.loads(os.environ.get("HPCEPM_INJECT", "[]"))]
LOG = os.environ.get("HPCEPM_INJECT_LOG")


def _path(fd: int) -> str:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return ""


def _note(rule: Rule, path: str, offset: int | None, nbytes: int) -> None:
    if LOG:
        with open(LOG, "a") as f:
            f.write(f"{_rank()} {rule.call} {rule.do} {path} {offset} {nbytes}\n")


def _rule(call: str, fd: int, offset: int | None, nbytes: int) -> tuple[Rule | None, str]:
    if not RULES:
        return None, ""
    path = _path(fd)
    for r in RULES:
        if r.wants(call, path, offset, nbytes):
            if r.wait:
                t0 = time.monotonic()
                while not os.path.exists(r.wait) and time.monotonic() - t0 < 120:
                    time.sleep(0.01)
            _note(r, path, offset, nbytes)
            return r, path
    return None, path


def _act(rule: Rule, write, *args):
    """Act on a matched call: raise, write half, or write all and stop. `write(*args)` is the real call
    with the data as its second argument."""
    if rule.do in _ERRNO:
        n = _ERRNO[rule.do]
        raise OSError(n, os.strerror(n))
    if rule.do == "short":
        data = memoryview(args[1]).cast("B")
        return write(args[0], data[: max(1, len(data) // 2)], *args[2:])
    done = write(*args)
    _stop(rule)
    return done


def _stop(rule: Rule) -> None:
    """Write the marker (this pid; temporary and rename, so a reader never sees it empty), then SIGSTOP."""
    if rule.marker:
        tmp = f"{rule.marker}.{os.getpid()}"
        with open(tmp, "w") as f:
            f.write(str(os.getpid()))
        os.replace(tmp, rule.marker)
    os.kill(os.getpid(), signal.SIGSTOP)


def pwrite(fd, data, offset):
    rule, _ = _rule("pwrite", fd, offset, len(memoryview(data).cast("B")))
    if rule is None:
        return _real["pwrite"](fd, data, offset)
    return _act(rule, _real["pwrite"], fd, data, offset)


def write(fd, data):
    rule, _ = _rule("write", fd, None, len(memoryview(data).cast("B")))
    return _real["write"](fd, data) if rule is None else _act(rule, _real["write"], fd, data)


def fsync(fd):
    rule, _ = _rule("fsync", fd if isinstance(fd, int) else fd.fileno(), None, 0)
    if rule is None:
        return _real["fsync"](fd)
    if rule.do in _ERRNO:
        n = _ERRNO[rule.do]
        raise OSError(n, os.strerror(n))
    if rule.do == "stop":
        done = _real["fsync"](fd)
        _stop(rule)
        return done
    raise ValueError(f"fsync cannot {rule.do}")


def install() -> None:
    os.pwrite, os.write, os.fsync = pwrite, write, fsync


def set_constants() -> None:
    import importlib

    for name, value in json.loads(os.environ.get("HPCEPM_INJECT_SET", "{}")).items():
        module, attr = name.rsplit(".", 1)
        mod = importlib.import_module(module)
        if not hasattr(mod, attr):
            raise AttributeError(f"HPCEPM_INJECT_SET: {module} has no {attr}")
        setattr(mod, attr, value)


if __name__ == "__main__":
    set_constants()
    install()
    module, sys.argv = sys.argv[1], sys.argv[1:]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
