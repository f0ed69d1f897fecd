"""Launch helpers for tests that run real `mpirun` (OpenMPI) or a single campaign process.

Ranks of one mpirun share its session (it is started with start_new_session) but each gets its own
process group, so "kill the whole mpirun" means every process of the session.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MPI_ENV = {
    "OMPI_ALLOW_RUN_AS_ROOT": "1",
    "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
    "OMPI_MCA_rmaps_base_oversubscribe": "1",
}
# Not set: OMPI_MCA_odls_base_sigkill_timeout. It would let mpirun's SIGTERM forwarding wait longer
# before SIGKILL, but mpirun also waits ~2x that long to exit whenever a rank exits non-zero (exit 2, 3).
# Tests signal the ranks directly (as srun does) or send SIGUSR1 to mpirun (forwarded, no SIGKILL).


def have_mpirun() -> bool:
    return shutil.which("mpirun") is not None


def mpirun_is_openmpi() -> bool:
    """Whether `mpirun` is OpenMPI's (its version line says so)."""
    try:
        out = subprocess.run(["mpirun", "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return False
    return "Open MPI" in out


def env(**extra: str) -> dict[str, str]:
    """The test environment: OpenMPI root/oversubscribe variables, this checkout first on PYTHONPATH."""
    e = dict(os.environ)
    e.update(MPI_ENV)
    e["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [e.get("PYTHONPATH")])])
    e.update(extra)
    return e


def campaign_cmd(n: int | None, *args: str, inject: bool = False) -> list[str]:
    """hpcepm-campaign ARGS under `mpirun -n n` (no core binding: FFT threads must float), or as one
    plain process when n is None; with inject, through tests/fault_inject.py (see inject_env)."""
    py = [sys.executable, "-m", *(["fault_inject"] if inject else []), "hpcepm.cli.campaign", *args]
    if n is None:
        return py
    return ["mpirun", "-n", str(n), "--bind-to", "none", *py]


def inject_env(rules: list[dict] | None = None, consts: dict | None = None, **extra: str) -> dict[str, str]:
    """env() for a campaign run through tests/fault_inject.py: its rules ($HPCEPM_INJECT), its module
    constants ($HPCEPM_INJECT_SET), tests/ on PYTHONPATH so that `-m fault_inject` is found."""
    e = env(**extra)
    if rules:
        e["HPCEPM_INJECT"] = json.dumps(rules)
    if consts:
        e["HPCEPM_INJECT_SET"] = json.dumps(consts)
    e["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parent), e["PYTHONPATH"]])
    return e


# Runs of start_injected: a rank that stopped itself at a named point stays stopped for ever when the
# test fails before continuing it, so tests/conftest.py kills whatever is left of them after each test.
INJECTED: list[subprocess.Popen] = []


def start_injected(n: int | None, *args: str, log: Path, rules: list[dict] | None = None,
                   consts: dict | None = None, **extra: str) -> subprocess.Popen:
    """start_campaign through tests/fault_inject.py with these rules and constants."""
    with open(log, "w") as fh:
        proc = subprocess.Popen(campaign_cmd(n, *args, inject=True), env=inject_env(rules, consts, **extra),
                                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO)
    INJECTED.append(proc)
    return proc


def kill_injected() -> None:
    """SIGKILL every process left of the runs of start_injected (stopped ones too), and forget them."""
    while INJECTED:
        proc = INJECTED.pop()
        kill_all(proc, signal.SIGKILL)
        try:
            wait_gone(proc, timeout=30)
        except subprocess.TimeoutExpired:
            pass


def run_campaign(n: int | None, *args: str, timeout: float = 120,
                 **extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(campaign_cmd(n, *args), env=env(**extra), capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def start_campaign(n: int | None, *args: str, log: Path, **extra: str) -> subprocess.Popen:
    """Start in a new session (so that every process of the run can be found and signalled)."""
    with open(log, "w") as fh:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(campaign_cmd(n, *args), env=env(**extra), stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=REPO)


def session_pids(sid: int) -> list[int]:
    """Every live process whose session id is `sid` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def rank_pids(proc: subprocess.Popen) -> list[int]:
    """The processes of a run other than mpirun itself (the ranks)."""
    return [p for p in session_pids(proc.pid) if p != proc.pid]


def kill_all(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    """Send `sig` to every process of the run at once (kill -9 of the whole mpirun)."""
    for pid in session_pids(proc.pid):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def wait_gone(proc: subprocess.Popen, timeout: float = 60) -> int:
    """Wait for mpirun and every process of its session; returns mpirun's exit code."""
    rc = proc.wait(timeout=timeout)
    t0 = time.monotonic()
    while session_pids(proc.pid) and time.monotonic() - t0 < timeout:
        time.sleep(0.05)
    return rc


def smoke_job(d: Path, output: str | Path = "out.h5", **repl: str) -> Path:
    """jobs/smoke.yaml written to d/job.yaml with its output replaced and each `old=new` text replaced."""
    smoke = (REPO / "jobs" / "smoke.yaml").read_text()
    text = re.sub(r"^output: .*$", f"output: {output}", smoke, flags=re.M)
    for old, new in repl.items():
        text = text.replace(old, new)
    d.mkdir(parents=True, exist_ok=True)
    p = d / "job.yaml"
    p.write_text(text)
    return p
