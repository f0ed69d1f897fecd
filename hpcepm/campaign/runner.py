"""Run one task: resume it from its checkpoint or start it, advance it (saving periodic checkpoints),
and record the outcome in the result file, in an order that a kill at any moment leaves consistent.

Write order of one task (row = the task's row, found by its key):

    attempts  ->  data columns, then status done (1), then the checkpoint file is removed
              or  checkpoint file, then status checkpointed (3)          (stopped by a signal)
              or  status failed (2)                                      (engine error)

A row says done only once its data are in the file; a checkpoint outlives its row's done status only
when a kill lands between the two, and the next run removes it (setup.drop_done_checkpoints).

Storage faults (hpcepm.tools.storage.StorageFault: a write refused by the file system) are not task
failures: the report carries the fault (`Report.fault`) and the campaign stops. A task whose
row could not be written saves its finished engine state as a checkpoint where space allows (the rerun
then writes the row without running the engine again); a task whose checkpoint could not be written
keeps its previous checkpoint, if any, and its row stays as it was.
"""

from __future__ import annotations

import logging
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import results as st
from ..tools.storage import StorageFault

log = logging.getLogger("hpcepm.campaign")


@dataclass
class Report:
    """What a worker tells the master about one task."""

    index: int
    outcome: str  # "done", "ckpt", "failed", "declined", "unsaved" (stopped by a fault, nothing saved)
    rank: int
    resumed: bool = False
    interrupted: bool = False
    engine_s: float = 0.0
    write_s: float = 0.0
    message: str = ""
    host: str = ""
    result: Any = None  # the Result, only when rank 0 writes for the workers
    fault: StorageFault | None = None  # a storage fault during this task: the campaign must stop


def warm_up() -> None:
    """Pay the engine's one-off start-up (numba cache loads, or the compile of a cold cache, which it
    logs) before the first task, not inside its cpu_s."""
    from ..model.warmup import compile_kernels

    compile_kernels(log=log.info)


def run_task(task, index: int, attempts: int, *, output: Path, model_hash: str,
             sink: st.ResultStore | None, should_stop: Callable[[], bool], rank: int, host: str,
             checkpoint_every_s: float = 0.0) -> Report:
    """Run (or resume) one task; write its row into `sink` (None: return the Result in the report, for
    apply_report on rank 0). `attempts` is this run's attempt number (the row's count + 1).

    With checkpoint_every_s > 0 the running engine's state is also saved every that many seconds (the
    row stays pending), so that a kill -9 loses at most that much of the task: restarts are bitwise
    exact, so the saves never change the result.
    """
    t0 = time.perf_counter()
    w0 = sink.write_s if sink is not None else 0.0
    rep = Report(index=index, outcome="unsaved", rank=rank, host=host)
    sim = None
    try:
        if sink is not None:
            sink.write_attempt(task.key, attempts)
        sim, rep.resumed = _start(task, output, model_hash)
        if advance(sim, task, output, model_hash, should_stop, checkpoint_every_s):
            result = sim.result()
            if sink is not None:
                sink.write_result(task.key, result, rank=rank, host=host)
                rep.outcome = "done"
                st.remove_checkpoint(output, task.key)
            else:
                rep.outcome, rep.result = "done", result
        else:
            st.save_checkpoint(output, task.key, sim.save_state(), model_hash)
            rep.outcome, rep.interrupted = "ckpt", True
            log.info("stopped %s at gamma=%.6g, checkpoint saved", task.key_str, float(sim.gamma))
            if sink is not None:
                sink.write_status(task.key, st.CHECKPOINTED)
    except StorageFault as exc:
        _after_fault(rep, exc, task, sim, output, model_hash, sink)
    except Exception as exc:  # an engine error fails this task, not the campaign
        rep.outcome = "failed"
        rep.message = f"{type(exc).__name__}: {exc}"
        log.error("task %s failed: %s\n%s", task.key_str, rep.message, traceback.format_exc())
        if sink is not None:
            try:
                sink.write_status(task.key, st.FAILED)
            except StorageFault as fexc:
                _after_fault(rep, fexc, task, None, output, model_hash, sink)
    rep.engine_s = time.perf_counter() - t0
    rep.write_s = (sink.write_s - w0) if sink is not None else 0.0
    return rep


def _start(task, output: Path, model_hash: str):
    """(the task's Simulation, whether it resumes from its checkpoint)."""
    from ..model.engine import Simulation

    state = st.load_checkpoint(output, task.key, model_hash)
    if state is not None:
        try:
            sim = Simulation.from_state(task.params, state)
            log.info("resuming %s from its checkpoint at gamma=%.6g", task.key_str, float(sim.gamma))
            return sim, True
        except (ValueError, KeyError, TypeError) as exc:  # e.g. a state of an older engine version
            log.warning("checkpoint of %s unusable (%s): starting from scratch", task.key_str, exc)
            st.remove_checkpoint(output, task.key)
    return Simulation(task.params, task.seed), False


def _after_fault(rep: Report, exc: StorageFault, task, sim, output: Path, model_hash: str,
                 sink: st.ResultStore | None) -> None:
    """A storage fault during `task`: record it in the report (the traceback at debug level only), and
    save the engine state where space allows, unless the fault was that very save."""
    rep.fault = exc
    rep.interrupted = True
    log.debug("storage fault in task %s: %s\n%s", task.key_str, exc.line(), traceback.format_exc())
    if rep.outcome in ("done", "ckpt", "failed"):  # only a write after the outcome failed
        return
    if sim is None or exc.what.startswith("checkpoint"):
        return
    try:
        st.save_checkpoint(output, task.key, sim.save_state(), model_hash)
        rep.outcome = "ckpt"
        if sink is not None:
            sink.write_status(task.key, st.CHECKPOINTED)
    except StorageFault as again:
        log.debug("task %s: no checkpoint either: %s", task.key_str, again.line())


def advance(sim, task, output: Path, model_hash: str, should_stop: Callable[[], bool],
            every_s: float) -> bool:
    """sim.advance() to the end, saving a checkpoint every `every_s` seconds of it (0: never); False if
    should_stop() said so first."""
    if not every_s > 0:
        return sim.advance(should_stop=should_stop)
    while True:
        due = time.monotonic() + every_s
        if sim.advance(should_stop=lambda due=due: should_stop() or time.monotonic() >= due):
            return True
        if should_stop():
            return False
        st.save_checkpoint(output, task.key, sim.save_state(), model_hash)
        log.info("periodic checkpoint of %s at gamma=%.6g", task.key_str, float(sim.gamma))


def apply_report(store: st.ResultStore, rep: Report, task, attempts: int, output: Path) -> None:
    """Rank-0 writer: write what a worker sent, in the order run_task would have. StorageFault if a write
    fails (the row then stays as it was before this report)."""
    t0 = time.perf_counter()
    store.write_attempt(task.key, attempts)
    if rep.outcome == "done":
        store.write_result(task.key, rep.result, rank=rep.rank, host=rep.host)
        st.remove_checkpoint(output, task.key)
    elif rep.outcome == "ckpt":
        store.write_status(task.key, st.CHECKPOINTED)
    elif rep.outcome == "failed":
        store.write_status(task.key, st.FAILED)
    rep.write_s += time.perf_counter() - t0
    rep.result = None
