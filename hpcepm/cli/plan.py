"""`hpcepm-campaign JOB --plan` and `hpcepm-campaign JOB --refine RESULTS.h5 --out NEW.yaml`: no MPI.

The campaign's parser gets these flags from `add_arguments`; its main calls `dispatch(args)` right after
parsing, before any signal handler or MPI start, and returns its exit code (cli.common's table): 0 done;
2 bad usage or input, one line on stderr naming it, nothing written; EXIT_SIGINT = 128 + SIGINT = 130 on
Ctrl-C (the shell's code for it), one line on stderr, nothing written. Once --refine starts writing its
job, SIGINT is ignored until the job and its printout are out (milliseconds): a job is written whole and
reported, or not at all. The planning itself is hpcepm.plan's (planner, refine, calibrate); this module
checks the flags, prints and writes.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path
from typing import Any

from ..errors import InputError
from .common import EXIT_OK, EXIT_SIGINT, report_usage

PROG = "hpcepm-campaign"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The planning flags of hpcepm-campaign (README.md, "Planning a campaign")."""
    g = p.add_argument_group("planning (no MPI, nothing is run)")
    g.add_argument(
        "--plan", action="store_true", help="print what the job will cost (per D and L, totals) and exit"
    )
    g.add_argument(
        "--slurm",
        metavar="SPEC",
        help="with --plan: ntasks=N,cpus-per-task=T,time=HH:MM:SS[,nodes=K][,mem=SIZE]",
    )
    g.add_argument("--json", action="store_true", help="with --plan / --refine: print one JSON object")
    g.add_argument(
        "--calibrate",
        metavar="FILE.h5",
        nargs="+",
        help="fit the cost model to the task times of these result files too",
    )
    g.add_argument(
        "--calibrate-here",
        action="store_true",
        help="measure the cost model on this machine first (a few minutes) and save it",
    )
    g.add_argument(
        "--refine",
        metavar="RESULTS.h5",
        nargs="+",
        help="write an extended job with R values and samples around the chi_dis peak; an L whose "
        "window would pass the cap of R values per L is kept as it is and said (exit 2, nothing written, "
        "only when that leaves no L to refine)",
    )
    g.add_argument("--out", metavar="NEW_JOB.yaml", help="with --refine: the job file to write")
    g.add_argument(
        "--target-error",
        metavar="E | rc=E,height=E,fwhm=E,ro=E",
        default=None,
        help="with --refine: the error each quantity must reach per the forecast (default rc=0.01,"
        "height=0.1,fwhm=0.3,ro=0.01; a quantity not named keeps its default); a single number: the "
        "relative error of the peak height alone, no forecast (the old rule)",
    )
    g.add_argument(
        "--budget",
        metavar="CORE_HOURS",
        type=float,
        default=None,
        help="with --refine: core-hours the added samples may cost (default: no limit)",
    )


PLAN_FLAGS = ("plan", "slurm", "json", "calibrate", "calibrate_here", "refine", "out", "target_error",
              "budget")


def wants_dispatch(args: argparse.Namespace) -> bool:
    """True when any planning flag is given: dispatch then runs it, or refuses a misuse (a planning
    flag must never be ignored by a real campaign run)."""
    return any(getattr(args, f, None) not in (None, False) for f in PLAN_FLAGS)


def _err(msg: object) -> int:
    return report_usage(PROG, None, msg)


def dispatch(args: argparse.Namespace) -> int:
    """Run --plan or --refine (flags checked here: exit 2 with a message on any misuse)."""
    if args.refine and args.plan:
        return _err("--plan and --refine are separate commands: give one")
    if getattr(args, "status", None) is not None or getattr(args, "shard", None) is not None:
        return _err("--plan / --refine take a job file and no --status or --shard")
    if args.job is None:
        return _err("--plan / --refine need the job file")
    if not args.refine:
        for flag in ("out", "target_error", "budget"):
            if getattr(args, flag) is not None:
                return _err(f"--{flag.replace('_', '-')} belongs to --refine")
    if not (args.plan or args.refine or args.calibrate_here):
        given = [
            f"--{f.replace('_', '-')}" for f in PLAN_FLAGS if getattr(args, f, None) not in (None, False)
        ]
        return _err(f"{', '.join(given)} belong(s) to --plan or --refine (a campaign run takes none of them)")
    try:
        return refine_main(args) if args.refine else plan_main(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted, nothing written", file=sys.stderr)
        return EXIT_SIGINT


def plan_main(args: argparse.Namespace) -> int:
    """--plan (and --calibrate-here alone): print the plan of the job, or its JSON."""
    from ..job import load_job
    from ..plan.calibrate import model_for, wall_cpu_notes
    from ..plan.costmodel import CalibrationError
    from ..plan.forecast import forecast_for
    from ..plan.planner import format_plan, plan_job, plan_json
    from ..plan.slurm import parse_slurm

    try:
        job = load_job(args.job)
        slurm = parse_slurm(args.slurm) if args.slurm is not None else None
        for f in args.calibrate or []:
            if not Path(f).is_file():
                raise CalibrationError(f"--calibrate {f}: no such file")
        dims = {d for d, _, _ in job.members()}
        model, source = model_for(args.calibrate or [], args.calibrate_here,
                                  log=lambda m: print(f"[calibrate] {m}", file=sys.stderr), dims=dims)
        plan = plan_job(job, model, source, slurm)
        for f in args.calibrate or []:
            plan.warnings += wall_cpu_notes(f, dims)
        plan.forecast = forecast_for(job, args.calibrate or [])
        plan.warnings += [f"forecast: {w}" for w in plan.forecast.warnings]
    except (InputError, OSError) as e:
        return _err(e)
    if not args.plan:  # --calibrate-here alone
        return EXIT_OK
    if args.json:
        print(json.dumps(plan_json(plan), indent=1, default=_jsonable, allow_nan=False))
    else:
        print(format_plan(plan))
    return EXIT_OK


def refine_main(args: argparse.Namespace) -> int:
    """--refine: check the flags and files, refine, build the new job in memory, write it (atomically),
    print the refinement and the plan of the added tasks (or --json). Nothing written on exit 2.

    An L whose window would hold more than the cap of R values per L (plan.windows.MAX_VALUES_PER_L) is
    not refined: its tasks are kept as they are, the others are refined and written, exit 0, with one
    line per capped L in the printout (and `capped` in --json) and on stderr. Exit 2, nothing written,
    only when every L with a window is capped: a job that adds nothing is not worth a file."""
    from ..job import load_job
    from ..model import variants
    from ..plan.calibrate import load_model, points_from_results, wall_cpu_notes
    from ..plan.planner import format_plan, plan_job, plan_json
    from ..plan.refine import (
        DEFAULT_TARGET,
        added_job,
        fmt_value,
        format_refinement,
        refine,
        refined_job,
        refinement_json,
    )
    from ..plan.sizing import DEFAULT_TARGETS, TargetError, parse_targets
    from ..plan.slurm import parse_slurm
    from ..tools.files import atomic_write

    try:
        parsed = dict(DEFAULT_TARGETS) if args.target_error is None else parse_targets(args.target_error)
    except TargetError as e:
        return _err(e)
    targets = parsed if isinstance(parsed, dict) else None
    target = DEFAULT_TARGET if targets is not None else parsed
    target_flag = (f"{target:g}" if targets is None
                   else ",".join(f"{k}={v:g}" for k, v in targets.items()))
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget > 0):
        return _err(f"--budget must be a number of core-hours > 0, got {args.budget}")
    if not args.out:
        return _err("--refine needs --out NEW_JOB.yaml (the job file to write)")
    out = Path(args.out)
    try:
        job = load_job(args.job)
        if out.exists() and out.resolve() == Path(args.job).resolve():
            return _err(f"--out {out}: that is the job being refined; write the new job to another file")
        if out.exists():
            return _err(f"--out {out}: exists; choose another name or delete it")
        if not out.resolve().parent.is_dir():
            return _err(f"--out {out}: directory {out.resolve().parent} does not exist")
        for f in args.refine:
            if not Path(f).is_file():
                return _err(f"--refine {f}: no such file")
        slurm = parse_slurm(args.slurm) if args.slurm else None
        print(f"[refine] reading {' '.join(args.refine)} (Ctrl-C: stop, nothing written)", file=sys.stderr)
        # The refined results calibrate the cost too, when their rows carry engine timings.
        timed = [f for f in args.refine if points_from_results(f)]
        dims = {d for d, _, _ in job.members()}
        model, source = load_model(list(args.calibrate or []) + timed, dims)
        r = refine(job, list(args.refine), model, target, args.budget, targets=targets)
        flags = f"--refine {' '.join(args.refine)} --out {args.out} --target-error {target_flag}"
        flags += f" --budget {args.budget:g}" if args.budget is not None else ""
        flags += f" --calibrate {' '.join(args.calibrate)}" if args.calibrate else ""
        axis = variants.get(job.variant).axis_name
        header = (
            f"Refined by `hpcepm-campaign {args.job} {flags}`:\n"
            f"{sum(r.added.values())} tasks added to the {job.n_tasks} of {args.job}, "
            f"predicted {r.added_core_h:.3g} core-hours.\n"
            "Same model part as the original job: it extends the same result file; rerun hpcepm-campaign "
            "on it.\n"
            + "\n".join(
                f"D={w.dim} L={w.L}: {w.status}, {axis}_c {fmt_value(w.x_c, w.x_c_err)}, FWHM "
                f"{fmt_value(w.fwhm, w.fwhm_err)}, step {w.step:g}"
                for w in r.windows
            )
            + "".join(f"\nD={c.dim} L={c.L}: not refined, its {c.status} window {c.lo:.4g}..{c.hi:.4g} at "
                      f"step {c.step:g} holds {c.count} {axis} values (cap {c.cap} per L)" for c in r.capped)
        )
        new = refined_job(job, r, out, header)
        delta = added_job(job, r)
        plan = plan_job(delta, model, source, slurm) if delta is not None else None
        if plan is not None:
            for f in list(args.calibrate or []) + timed:
                plan.warnings += wall_cpu_notes(f, dims)
    except (InputError, OSError) as e:
        return _err(e)
    if args.json:
        obj = {"out": str(out), "target_error": target if targets is None else targets,
               "budget_core_hours": args.budget,
               **refinement_json(r), "plan_of_added": plan_json(plan) if plan else None}
        text = json.dumps(_finite(obj), indent=1, default=_jsonable)
    else:
        text = "\n".join([format_refinement(r, job), f"wrote {out}"]
                         + ([format_plan(plan)] if plan is not None else []))
    # From here on the job is written whole and reported: Ctrl-C is held off (module docstring).
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        try:
            atomic_write(out, lambda tmp: tmp.write_text(new.text, encoding="utf-8"))
        except OSError as e:
            return _err(f"--out {out}: cannot write ({e})")
        print(text)
        for c in r.capped:  # also where only stdout is redirected (or is --json)
            print(f"{PROG}: warning: {c.line()}", file=sys.stderr)
    finally:
        signal.signal(signal.SIGINT, previous)
    return EXIT_OK


def _jsonable(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        v = o.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def _finite(o: Any) -> Any:
    """Non-finite floats as null (JSON has no NaN)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o
