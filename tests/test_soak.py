"""Soak: one 2D job interrupted again and again at random moments, by kill -9 of mpirun, kill -9 of one
worker rank, SIGTERM to the ranks and SIGUSR1 to mpirun, each followed by a resume; after every
interruption the rows done equal an uninterrupted run's, and the final file is bitwise identical to it.

    python tests/test_soak.py --count 50 [--seed S] [--keep DIR]     # by hand: the README's figure
    pytest tests/test_soak.py -m slow                                # CI: HPCEPM_SOAK_COUNT (default 4)

Each block of four interruptions uses the four kinds in a random order, each at a random moment: the
block's first one after the process start (often before the stop handlers are installed: then the
signal kills, like kill -9), the others after this run's first task has started (its attempt is in the
file), so that a slow start-up (a loaded machine: seconds of imports) does not turn every interruption
into a start-up kill that never lands mid-task.
The job grows with the count (ten L = 256 tasks per interruption, with periodic checkpoints every 0.5 s,
and smaller ones), and the latest moment is capped from the reference run's time: the moments of all
interruptions add up to at most 70% of it, so the interrupted runs, each as fast as the reference at
best and each paying its own start-up, cannot finish the job before the last interruption, on a machine
of any speed (the cap is at most 6 s, at least 0.5 s).

CI runs one block (4): every kind once, at random moments, on a job half the size of two blocks' (the
job and so the soak's time grow with the count; on the shared 2-core AMD EPYC machine, load ~10:
1366 s for 8, 466 s for 4); the long soak is the by-hand run above.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fault_helpers as fh  # noqa: E402
import h5py  # noqa: E402
import mpi_helpers as mh  # noqa: E402
import pytest  # noqa: E402

KINDS = ("kill9-mpirun", "kill9-worker", "SIGTERM-ranks", "SIGUSR1-mpirun")
JOB = """name: soak
seed: 2026
gamma_max: 1.0
dgamma: 0.01
output: {output}
ensembles:
  - dim: 2
    L: [64, 128, 256]
    R: [0.3, 0.5]
    samples: {{64: 4, 128: 2, 256: {n256}}}
"""
CHECKPOINT_EVERY = "0.5"


def job_text(output: Path, count: int) -> str:
    return JOB.format(output=output, n256=5 * max(1, count))


def _rank_of(pid: int) -> int | None:
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    for item in env:
        if item.startswith(b"OMPI_COMM_WORLD_RANK="):
            return int(item.split(b"=", 1)[1])
    return None


def interrupt(proc: subprocess.Popen, kind: str) -> str:
    """Deliver one interruption; returns what was done (a worker kill falls back to mpirun's)."""
    if kind == "kill9-worker":
        workers = [p for p in mh.rank_pids(proc) if (_rank_of(p) or 0) >= 1]
        if workers:
            os.kill(random.choice(workers), signal.SIGKILL)
            return kind
        kind = "kill9-mpirun"
    if kind == "kill9-mpirun":
        proc.kill()
    elif kind == "SIGTERM-ranks":
        for pid in mh.rank_pids(proc):
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    else:
        proc.send_signal(signal.SIGUSR1)
    return kind


def attempts_sum(out: Path) -> int:
    """Sum of the file's attempts column, read while a run writes it (0 before the file exists)."""
    try:
        with h5py.File(out, "r", locking=False) as f:
            return int(f["tasks/attempts"][:].sum())
    except (OSError, KeyError):
        return 0


def soak(d: Path, count: int, seed: int = 1, log=print) -> dict:
    """Run the soak in folder `d`; returns its figures. AssertionError on any lost or differing row."""
    random.seed(seed)
    d.mkdir(parents=True, exist_ok=True)
    (d / "ref").mkdir(exist_ok=True)
    ref_job = d / "ref" / "job.yaml"
    ref_job.write_text(job_text(d / "ref" / "ref.h5", count))
    t0 = time.monotonic()
    r = mh.run_campaign(3, str(ref_job), timeout=3600)
    assert r.returncode == 0, r.stderr
    ref_s = time.monotonic() - t0
    latest = min(6.0, max(0.5, 0.7 * ref_s / max(1, count)))
    job = d / "job.yaml"
    out = d / "soak.h5"
    job.write_text(job_text(out, count))
    kinds: Counter = Counter()
    codes: Counter = Counter()
    stop_s: list[float] = []
    t_soak = time.monotonic()
    done = False
    order: list[str] = []
    for i in range(count):
        if not order:
            order = random.sample(KINDS, len(KINDS))
        n = random.choice((2, 3))
        proc = mh.start_campaign(n, str(job), "--checkpoint-every", CHECKPOINT_EVERY, log=d / f"run{i}.log")
        moment = random.uniform(0.2, latest)
        early = i % len(KINDS) == 0  # counted from the process start, else from its first task's start
        if not early:
            a0, t_wait = attempts_sum(out), time.monotonic()
            while attempts_sum(out) <= a0 and proc.poll() is None:
                assert time.monotonic() - t_wait < 900, f"run {i}: no task started"
                time.sleep(0.02)
        t_start = time.monotonic()
        while time.monotonic() - t_start < moment and proc.poll() is None:
            time.sleep(0.02)
        if proc.poll() is not None:  # finished before the moment came
            rc = mh.wait_gone(proc)
            assert rc == 0, (d / f"run{i}.log").read_text()
            done = True
            break
        kind = interrupt(proc, order.pop())
        t_sig = time.monotonic()
        try:
            rc = mh.wait_gone(proc, timeout=180)
        except subprocess.TimeoutExpired:
            mh.kill_all(proc)
            raise AssertionError(f"interruption {i} ({kind}): the run did not end") from None
        if kind.startswith("SIG"):
            stop_s.append(time.monotonic() - t_sig)
        kinds[kind] += 1
        codes[rc] += 1
        if out.exists():
            fh.assert_done_rows_intact(out, d / "ref" / "ref.h5")
        log(f"interruption {i + 1}/{count}: {kind} {moment:.2f} s after the "
            f"{'start' if early else 'first task'} (n={n}), exit {rc}, "
            f"{fh.done_count(out)} rows done")
    finals = 0
    while not done:
        finals += 1
        assert finals <= 3, "the resumes did not finish the job"
        r = mh.run_campaign(3, str(job), timeout=3600)
        assert r.returncode in (0, 3), r.stderr
        done = r.returncode == 0
    fh.assert_same(out, d / "ref" / "ref.h5")
    assert not fh.temporaries(d) and not list(d.glob("soak.h5.ckpt/*"))
    return {"interruptions": sum(kinds.values()), "by_kind": dict(kinds), "exit_codes": dict(codes),
            "tasks": fh.done_count(out), "reference_s": round(ref_s, 1), "latest_moment_s": round(latest, 2),
            "soak_s": round(time.monotonic() - t_soak, 1),
            "max_stop_s": round(max(stop_s), 2) if stop_s else None, "identical": True}


@pytest.mark.slow
@pytest.mark.mpi
@pytest.mark.skipif(not mh.have_mpirun(), reason="mpirun not installed")
def test_soak(tmp_path):
    count = int(os.environ.get("HPCEPM_SOAK_COUNT", str(len(KINDS))))  # one block
    figures = soak(tmp_path, count)
    assert figures["interruptions"] == count, figures
    assert figures["max_stop_s"] is None or figures["max_stop_s"] < 30, figures


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=50, help="interruptions (default 50)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--keep", type=Path, help="folder to run in (kept); default a temporary one")
    args = p.parse_args()
    import tempfile

    d = args.keep or Path(tempfile.mkdtemp(prefix="hpcepm-soak-"))
    figures = soak(d, args.count, args.seed)
    print(json.dumps(figures, sort_keys=True))
    return 0 if figures["interruptions"] == args.count else 1


if __name__ == "__main__":
    sys.exit(main())
