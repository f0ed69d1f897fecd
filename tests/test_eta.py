"""The campaign's hand-out order and ETA from the planner's per-task prediction (issue 26): a stopped
sample and a full curve of the same L are priced apart (hpcepm.cli.campaign.predicted_seconds), the
largest predicted task goes first (hpcepm.campaign.scheduler.todo_order), and the ETA is the predicted
seconds left scaled by what the tasks done measured (hpcepm.campaign.progress.Progress.line)."""

from __future__ import annotations

import math
import re
from pathlib import Path
from types import SimpleNamespace

import h5py
import mpi_helpers as mh
import numpy as np
import pytest

from hpcepm.campaign.progress import Progress
from hpcepm.campaign.scheduler import todo_order
from hpcepm.cli.campaign import predicted_seconds
from hpcepm.job import load_job
from hpcepm.model import stops

# A stopped core (dn_final, low R) and full-curve wings (gamma_max, high R) at two sizes: 20 tasks, ~1 s.
JOB = """name: eta
variant: standard
seed: 31
gamma_max: 1.0
dgamma: 0.02
threads: 1
stop: dn_final
output: eta.h5
ensembles:
  - {dim: 2, L: [16, 48], R: [0.1, 0.2], samples: 3}
  - {dim: 2, L: [16, 48], R: [0.45, 0.6], samples: 2, stop: gamma_max}
"""
HANDOUT = re.compile(r"DEBUG task (\S+) -> rank (\d+)")


def fake_tasks(spec: list[tuple[int, int]]) -> list[SimpleNamespace]:
    """Tasks with what Progress reads (key, cost): `spec` = [(L, count)], 2D, cost N^2 as Task.cost."""
    out = []
    for L, n in spec:
        out += [SimpleNamespace(key=(2, L, 0.3, math.nan, s), cost=float(L**2) ** 2) for s in range(n)]
    return out


def eta_s(p: Progress, now: float) -> int:
    """The ETA of the progress line at `now`, in seconds."""
    eta = re.search(r"ETA (\S+)", p.line(now=now)).group(1)
    parts = [int(x) for x in eta.split(":")]
    return sum(v * 60**k for k, v in enumerate(reversed(parts)))


def test_eta_from_predicted_seconds_convention():
    """ETA = el * (engine s left) / S with engine s left = sum_left p_i * S / sum_done p_i, i.e.
    ETA = el * sum_left p_i / sum_done p_i (p_i the planner's seconds of task i, S the engine seconds done
    this run, el the elapsed wall time): exact when every task takes the same multiple of its prediction,
    whatever the order; the per-(D, L) mean it replaces is off by 15x and 15x the other way.
    2D L = 256: 40 stopped samples predicted 1 s, 4 full curves predicted 50 s; L = 512: 2 full curves
    predicted 400 s, none run yet; the machine is 1.5x slower than predicted; one process (el = S)."""
    tasks = fake_tasks([(256, 44), (512, 2)])
    pred = [1.0] * 40 + [50.0] * 4 + [400.0] * 2
    todo = list(range(len(tasks)))
    truth_all = 1.5 * sum(pred)  # 1380 s

    def run(order: list[int], k: int, predicted) -> tuple[Progress, float]:
        p = Progress.of(tasks, [False] * len(tasks), todo, 10.0, predicted)
        p.start = 0.0
        el = 0.0
        for i in order[:k]:
            el += 1.5 * pred[i]
            p.task_done((2, tasks[i].key[1]), 1.5 * pred[i], i)
        return p, el

    new = todo_order(tasks, [False] * len(tasks), pred)
    # the planner's order: the two L = 512 curves, then the L = 256 curves, then the stopped samples
    assert new[:2] == [44, 45] and new[2:6] == [40, 41, 42, 43] and new[6:] == list(range(40))
    p, el = run(new, 4, pred)  # 2 x 600 s + 2 x 75 s done
    assert el == 1350.0 and eta_s(p, el) == round(truth_all - el) == 2 * 75 + 40 * 1.5
    assert p.task_seconds(0, (2, 256)) == pytest.approx(1.5) and p.task_seconds(44, (2, 512)) == 600.0
    # the per-(D, L) mean it replaces takes every L = 256 task left for a 75 s curve: 3150 s
    p_old, el = run(new, 4, None)
    assert eta_s(p_old, el) > 10 * (truth_all - el), p_old.line(now=el)

    # Task.cost's order (equal cost at one L, then job order: the stopped samples before the curves)
    old = todo_order(tasks, [False] * len(tasks))
    assert old == [44, 45, *range(44)]
    p, el = run(old, 32, pred)  # L = 512 and 30 stopped samples done; 10 of them and 4 curves left
    assert eta_s(p, el) == round(truth_all - el) == 10 * 1.5 + 4 * 75
    # ... where the mean of L = 256 so far (1.5 s) read 21 s: the "ETA 0:22 with 3 min 45 s left"
    p_old, el = run(old, 32, None)
    assert eta_s(p_old, el) < (truth_all - el) / 10, p_old.line(now=el)


def test_eta_carries_the_parallel_efficiency():
    """With W workers el < S: the ETA is el * sum_left p / sum_done p, not S * ..., so 4 workers that
    did 400 predicted s in 100 s of wall time have 100 s left for 400 predicted s more."""
    tasks = fake_tasks([(64, 8)])
    pred = [100.0] * 8
    p = Progress.of(tasks, [False] * 8, list(range(8)), 10.0, pred)
    p.start = 0.0
    assert "ETA ?" in p.line(now=50.0)  # nothing done: no ratio yet
    for i in range(4):
        p.task_done((2, 64), 110.0, i)  # 440 engine s in 100 s of wall time
    assert eta_s(p, 100.0) == 100


def test_todo_order_largest_predicted_first():
    """Not done, by decreasing predicted seconds, ties in job order; without a prediction by Task.cost."""
    tasks = fake_tasks([(16, 3), (32, 3)])
    pred = [5.0, 1.0, 5.0, 2.0, 9.0, 2.0]
    done = [False, False, False, False, False, True]
    assert todo_order(tasks, done, pred) == [4, 0, 2, 3, 1]
    assert todo_order(tasks, done) == [3, 4, 0, 1, 2]


def hand_out(log: str) -> list[str]:
    return [k for k, _ in HANDOUT.findall(log)]


def rows(path: Path) -> dict[str, dict[str, bytes]]:
    """Per task key: every obs/* entry and the deterministic task columns, as bytes."""
    from hpcepm.results import hdf5 as st

    with h5py.File(path, "r") as f:
        keys = st._file_keys(f)
        cols = {f"obs/{k}": f["obs"][k][...] for k in f["obs"]}
        cols.update({f"tasks/{c}": f["tasks"][c][...] for c in ("seed_key", "status", "steps", "events")})
    return {k: {c: np.ascontiguousarray(v[i]).tobytes() for c, v in cols.items()} for i, k in enumerate(keys)}


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory) -> tuple[Path, str]:
    d = tmp_path_factory.mktemp("eta_serial")
    (d / "job.yaml").write_text(JOB)
    r = mh.run_campaign(None, str(d / "job.yaml"), "--debug")
    assert r.returncode == 0, r.stderr
    return d, r.stderr


def test_campaign_hands_out_largest_predicted_first(serial_run):
    """One process, --debug: the tasks run in the planner's order, the full curves of L = 48 first, before
    L = 48's stopped samples (which Task.cost, N^2 gamma_max, cannot tell apart from the curves: the job
    lists them first, so Task.cost's order starts with them); the last progress line reads ETA 0:00."""
    d, log = serial_run
    tasks = load_job(d / "job.yaml").tasks()
    pred = predicted_seconds(tasks)
    assert pred is not None and "cannot price" not in log
    order = hand_out(log)
    assert order == [tasks[i].key_str for i in todo_order(tasks, [False] * len(tasks), pred)], log
    stop = {t.key_str: (t.params.L, t.params.stop) for t in tasks}
    assert [stop[k] for k in order[:4]] == [(48, stops.FULL_RUN)] * 4, order
    assert order != [tasks[i].key_str for i in todo_order(tasks, [False] * len(tasks))]
    assert re.findall(r"progress: (\d+)/20 done.*ETA (\S+)", log)[-1] == ("20", "0:00"), log


@pytest.mark.mpi
def test_order_under_mpirun_and_rows_bitwise_equal(serial_run, tmp_path):
    """mpirun -n 2 (one worker): the master hands out the same order; every row is bitwise the serial
    run's (each task has its own seed: the order never reaches a result)."""
    d, log = serial_run
    (tmp_path / "job.yaml").write_text(JOB)
    r = mh.run_campaign(2, str(tmp_path / "job.yaml"), "--debug")
    assert r.returncode == 0, r.stderr
    assert hand_out(r.stderr) == hand_out(log) and {w for _, w in HANDOUT.findall(r.stderr)} == {"1"}
    assert rows(tmp_path / "eta.h5") == rows(d / "eta.h5")


def test_unpriceable_calibration_falls_back_to_cost_order(tmp_path):
    """A calibration that cannot price the job (here an unreadable one) never fails the run: one log line
    says so, the tasks go by Task.cost (ties in job order), the ETA by the per-(D, L) means."""
    bad = tmp_path / "calibration.json"
    bad.write_text("{not json")
    (tmp_path / "job.yaml").write_text(JOB)
    r = mh.run_campaign(None, str(tmp_path / "job.yaml"), "--debug", HPCEPM_PLAN_CALIBRATION=str(bad))
    assert r.returncode == 0, r.stderr
    assert len(re.findall(r"INFO order and ETA by task size \(N\^2 gamma_max\): the calibration cannot "
                          r"price this job \(.*unreadable calibration", r.stderr)) == 1, r.stderr
    tasks = load_job(tmp_path / "job.yaml").tasks()
    assert hand_out(r.stderr) == [tasks[i].key_str for i in todo_order(tasks, [False] * len(tasks))]
    assert re.findall(r"progress: (\d+)/20 done.*ETA (\S+)", r.stderr)[-1] == ("20", "0:00")
