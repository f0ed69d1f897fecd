"""Where the cost model's numbers come from: engine runs on this machine, or the rows of result files.

Sources, in the order `load_model` looks for them:

1. `--calibrate FILE.h5 ...`: the done rows of result files (their counters and `cpu_s`, or `wall_s` for
   jobs with several FFTW threads), one point per (D, L, R or M, gamma_max, threads), on top of the saved
   calibration below (whose unit times and fitted machine terms they rescale: `machinefit.scale_machine`).
   A row's time is first divided by the bandwidth slow-down of the run that made it: busy = number of
   distinct ranks on its host among the done rows, times the job's threads.
2. The calibration saved by `--calibrate-here` on this host: $HPCEPM_PLAN_CALIBRATION if set, else
   ~/.cache/hpcepm/plan-calibration-<host>.json.
3. The calibration shipped in the package (hpcepm/plan/calibration.json), measured on the development
   machine (its `meta` says which, with the load it was measured under).

A new calibration is measured on this machine by plan/measure.py (`calibrate_here`, and the partial
remeasurements of `python -m hpcepm.plan.calibrate --units-only / --stops-only / --precision-only /
--paths-only`).
"""

from __future__ import annotations

import os
import platform
from collections.abc import Callable, Collection, Sequence
from pathlib import Path

import numpy as np

from ..model import paths, stops, variants
from .costmodel import CalibrationError, CostModel, build
from .counts import FILE_COUNTS, Point

PACKAGED = Path(__file__).with_name("calibration.json")


def user_calibration_path() -> Path:
    env = os.environ.get("HPCEPM_PLAN_CALIBRATION")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "hpcepm" / f"plan-calibration-{platform.node() or 'host'}.json"


def machines_of(meta: dict) -> str:
    """Which machine measured what in a calibration's meta: its own host, CPU, cores and date, and those of
    the stop-rule factors, precision ratios and path ratios where another session (another machine)
    measured them (and whether they are provisional)."""

    def one(m: dict) -> str:
        return (f"{m.get('host', '?')}, {m.get('cpu', '?')}, {m.get('cores', '?')} cores, "
                f"{str(m.get('date', '?'))[:10]}")

    out = f"unit times, counts and machine terms on {one(meta)}"
    for key, what in (("stops_measured", "stop-rule factors"), ("precision_measured", "precision ratios"),
                      ("paths_measured", "lazy / eager path ratios"),
                      ("counts_measured", "counts of large lattices (any machine's)")):
        m = meta.get(key)
        if isinstance(m, dict):
            same = all(m.get(k) == meta.get(k) for k in ("host", "cpu", "cores"))
            out += f"; {what} on {'the same machine, ' + str(m.get('date', '?'))[:10] if same else one(m)}"
            if m.get("provisional"):
                out += f" (provisional: {m.get('samples', '?')} sample(s) each, {m.get('seeds', '?')})"
    return out


def base_model() -> tuple[CostModel, str]:
    """(the saved calibration of this host if there is one, else the packaged one; where it comes from:
    which machine measured each part, machines_of)."""
    p = user_calibration_path()
    if p.is_file():
        m = CostModel.load(p)
        return m, f"{p} ({machines_of(m.meta)})"
    if not PACKAGED.is_file():
        raise CalibrationError(f"the packaged calibration {PACKAGED} is missing; run --calibrate-here")
    m = CostModel.load(PACKAGED)
    return m, f"packaged hpcepm/plan/calibration.json ({machines_of(m.meta)})"


def load_model(result_files: Sequence[str] = (),
               dims: Collection[int] | None = None) -> tuple[CostModel, str]:
    """The model to plan with and a one-line description of where it comes from (module docstring). With
    `dims` (the job's dimensions) only the result files' task times of those dimensions count, and a file
    with none says that it cannot calibrate this job."""
    base, where = base_model()
    if not result_files:
        return base, where
    return _with_results(base, where, result_files, dims)


def _with_results(base: CostModel, where: str, result_files: Sequence[str],
                  dims: Collection[int] | None) -> tuple[CostModel, str]:
    per_file = {f: points_from_results(f) for f in result_files}
    if not any(per_file.values()):
        raise CalibrationError(f"no done task in {', '.join(result_files)}: nothing to calibrate with")
    pts, unusable = [], []
    for f, fp in per_file.items():
        use = [p for p in fp if dims is None or p.dim in dims]
        if fp and not use:
            have = ", ".join(f"D={d}" for d in sorted({p.dim for p in fp}))
            unusable.append(f"--calibrate {f}: its {sum(p.n for p in fp)} task time(s) are {have}, the job "
                            f"is {', '.join(f'D={d}' for d in sorted(dims or ()))}: it cannot calibrate this "
                            "job (not used)")
        pts += use
    if not pts:
        return base, "; ".join([where, *unusable])
    model = extend(base, pts)
    n = sum(p.n for p in pts)
    used = [f for f, fp in per_file.items() if any(dims is None or p.dim in dims for p in fp)]
    return model, "; ".join([f"{where} + {n} task time(s) from {', '.join(used)}", *unusable])


def model_for(result_files: Sequence[str] = (), measure_here: bool = False,
              log: Callable[[str], None] | None = None,
              dims: Collection[int] | None = None) -> tuple[CostModel, str]:
    """(model, where it comes from) for --plan: calibrate_here first when `measure_here` (then extended by
    the result files' points), else load_model(result_files, dims)."""
    if not measure_here:
        return load_model(result_files, dims)
    from .measure import calibrate_here  # measuring imports the engine: only when asked

    model, path = calibrate_here(log=log)
    if not result_files:
        return model, f"{path} (just measured)"
    return _with_results(model, f"{path} (just measured)", result_files, dims)


def extend(base: CostModel, pts: list[Point]) -> CostModel:
    """Refit with result-file points added (their counts pool with the saved ones; their times scale
    the machine terms)."""
    keep = [p for p in base.points]
    meta = dict(base.meta)
    meta["extended_with"] = sorted({p.source for p in pts})
    return build(keep + pts, base.units, base.slowdown, meta, machine_prior=base.machine,
                 precision=base.precision, paths=base.paths)


# ------------------------------------------------------------------------------------------ result files


def points_from_results(path: str) -> list[Point]:
    """One Point per (dim, L, R/M, threads, stop rule) of the done rows of a result file (module docstring;
    a file written before obs/stop ran every sample to gamma_max), read by hpcepm.analysis.reader. Its
    engine path is its lattice's default in the job's precision (paths.default_path): the engine chooses
    by size, so a pilot's lazy-size rows hold lazy times (costmodel, "Engine path"). Its
    sparse_events count is the rows' own where the file has the engine counter `sparse_events` (every
    row of the point >= 0), else NaN (the cost model estimates it from the calibration)."""
    from ..analysis.reader import ResultFileError, read_results

    try:
        camp = read_results([path])
    except ResultFileError as e:
        raise CalibrationError(str(e)) from None
    cols = camp.columns
    rule = [stops.by_code(int(c)).name for c in cols["stop"]]
    x = np.array([variants.control_value(camp.variant, R, M) for R, M in zip(camp.R, camp.M, strict=True)])
    gamma = float(camp.gamma[-1])
    # done rows with a time and real counters (a row without events cannot be an engine run)
    done = np.flatnonzero(camp.done & np.isfinite(camp.cpu_s) & (camp.cpu_s > 0) & (cols["events"] > 0))
    if done.size == 0:
        return []
    # Workers per host during the run: distinct ranks that finished tasks there.
    busy_of: dict[bytes, int] = {}
    for h in np.unique(camp.host[done]):
        sel = done[camp.host[done] == h]
        busy_of[bytes(h)] = len(set(camp.rank[sel].tolist()))
    keys: dict[tuple, list[int]] = {}
    for i in done:
        keys.setdefault(
            (int(camp.dim[i]), int(camp.L[i]), float(x[i]), int(camp.threads[i]), rule[i]), []
        ).append(int(i))
    base, _ = base_model()  # its slow-down factors de-rate the rows' times
    out = []
    for (dim, L, xv, threads, stop), rows in sorted(keys.items()):
        rows_a = np.array(rows)
        tcol = camp.wall_s if threads > 1 else camp.cpu_s
        ts = []
        for i in rows_a:
            busy = busy_of[bytes(camp.host[i])] * threads
            ts.append(float(tcol[i]) / base.slowdown_factor(dim, L, busy))
        ts_a = np.array(ts)
        # sparse_events NaN where a row does not know it: then estimated from the calibration (costmodel)
        counts = {c: float(np.mean(cols[c][rows_a])) for c in FILE_COUNTS}
        sparse = cols.get("sparse_events")
        counts["sparse_events"] = (float(np.mean(sparse[rows_a])) if sparse is not None
                                   and bool(np.all(sparse[rows_a] >= 0)) else float("nan"))
        out.append(
            Point(
                camp.variant,
                dim,
                L,
                xv,
                gamma,
                threads,
                len(rows),
                counts,
                float(ts_a.mean()),
                float(ts_a.std(ddof=1)) if len(rows) > 1 else 0.0,
                source=Path(path).name,
                stop=stop,
                path=paths.default_path(dim, L, camp.precision),
            )
        )
    return out


WALL_CPU_FLAG = 2.0  # a result file's (D, L) whose wall time is this many times its CPU time is flagged
WALL_CPU_MIN_S = 1.0  # ... when its tasks take this many CPU seconds on average: in shorter ones the row
# writes and the master's round trips dominate the wall time (measured: 3.7x at 2D L = 16, ~10 ms tasks)


def wall_cpu_notes(path: str, dims: Collection[int] | None = None) -> list[str]:
    """One line per (D, L) of a result file's done one-thread rows whose summed wall time is at least
    WALL_CPU_FLAG times their summed CPU time (workers waiting: more processes than cores, or I/O), among
    those whose tasks average WALL_CPU_MIN_S of CPU or more: the planner predicts CPU time, so that
    machine's wall times were that much longer."""
    from ..analysis.reader import ResultFileError, read_results

    try:
        camp = read_results([path])
    except ResultFileError as e:
        raise CalibrationError(str(e)) from None
    ok = (camp.done & (camp.threads == 1) & np.isfinite(camp.cpu_s) & (camp.cpu_s > 0)
          & np.isfinite(camp.wall_s))
    out = []
    for d, L in sorted({(int(d), int(L)) for d, L in zip(camp.dim[ok], camp.L[ok], strict=True)}):
        if dims is not None and d not in dims:
            continue
        sel = ok & (camp.dim == d) & (camp.L == L)
        ratio = float(np.sum(camp.wall_s[sel]) / np.sum(camp.cpu_s[sel]))
        if ratio >= WALL_CPU_FLAG and float(np.mean(camp.cpu_s[sel])) >= WALL_CPU_MIN_S:
            out.append(f"{path}: D={d} L={L}: wall time {ratio:.2g}x the CPU time over {int(sel.sum())} "
                       "task(s) (workers waiting for a core, or for I/O): the plan predicts CPU time; on "
                       "that machine, with that load, tasks took that many times longer")
    return out


# ------------------------------------------------------------------------------------------ engine runs


def baseline_of(model: CostModel) -> int:
    v = model.meta.get("baseline_rss")
    return int(v) if v else 200 * 2**20


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """--sizes D:L,D:L,...: [(D, L), ...]; CalibrationError naming the bad item."""
    out = []
    for item in text.split(","):
        d, sep, L = item.strip().partition(":")
        if not sep or not d.strip().isdigit() or not L.strip().isdigit():
            raise CalibrationError(f"--sizes: {item.strip()!r} is not D:L (e.g. 2:1024,3:64)")
        out.append((int(d), int(L)))
    return out


def main(argv: list[str] | None = None) -> int:
    """python -m hpcepm.plan.calibrate [--out PATH] [--samples N]: calibrate_here from the shell (the
    packaged calibration.json was made with --out hpcepm/plan/calibration.json --samples 4, its stopped-run
    points with --stops-only --samples 8, its count points with --counts-only --samples 2, its paths table
    with --paths-only, meta.counts_measured and meta.paths_measured say how). Bad
    input (a flag, --sizes, a calibration that cannot be read): one line on stderr, exit 2, nothing
    written."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m hpcepm.plan.calibrate")
    ap.add_argument("--out", default=None, help="where to save (default: the user calibration path)")
    ap.add_argument("--samples", type=int, default=2, help="engine samples per (D, L, R) (default 2)")
    ap.add_argument("--passes", type=int, default=2, help="passes over the unit-time table (default 2)")
    ap.add_argument(
        "--units-only",
        action="store_true",
        help="measure the unit times again and refit, keeping the engine points and slow-down of --out",
    )
    ap.add_argument(
        "--stops-only",
        action="store_true",
        help="run the engine points of the stop rules (dn_final) again and refit, keeping the rest of --out",
    )
    ap.add_argument(
        "--precision-only",
        action="store_true",
        help="measure the float32 / float64 speed ratios again, keeping the rest of --out",
    )
    ap.add_argument(
        "--paths-only",
        action="store_true",
        help="measure the lazy / eager engine path time ratios again (both stop rules), keeping the rest of "
        "--out",
    )
    ap.add_argument(
        "--counts-only",
        action="store_true",
        help="run the count points of large lattices again (their counts only, on the default engine path) "
        "and refit, keeping the rest of --out",
    )
    ap.add_argument("--sizes", default=None, metavar="D:L,...",
                    help="--paths-only: the lattices (default 2:1024,2:2048,3:48,3:64,3:96); --counts-only: "
                    "some of 2:512,2:1024,2:2048,3:48,3:64,3:96 (default all)")
    ap.add_argument("--x", default=None, metavar="X,...",
                    help="--counts-only: only these of the sizes' x values (R, or M)")
    ap.add_argument("--block", type=int, default=None,
                    help="--paths-only: the lazy path's block side (default: the engine's, paths.BLOCK_SIDE)")
    ap.add_argument("--rules", default=None, metavar="RULE,...",
                    help="--paths-only: the stop rules to measure (default both); the others' rows are kept")
    a = ap.parse_args(argv)
    from .measure import (
        PATH_RULES,
        PATH_SIZES,
        calibrate_here,
        parse_count_sizes,
        remeasure_counts,
        remeasure_paths,
        remeasure_precision,
        remeasure_stops,
        remeasure_units,
    )

    try:
        if ((a.block is not None or a.rules is not None) and not a.paths_only) or (
                a.sizes is not None and not (a.paths_only or a.counts_only)):
            raise CalibrationError("--sizes, --block and --rules go with --paths-only (--sizes also with "
                                   "--counts-only)")
        if a.x is not None and not a.counts_only:
            raise CalibrationError("--x goes with --counts-only")
        if a.counts_only:
            if a.samples < 1:
                raise CalibrationError(f"--samples {a.samples}: at least one sample")
            runs = parse_count_sizes(a.sizes, a.x)
            remeasure_counts(a.out or user_calibration_path(), samples=a.samples, runs=runs)
            return 0
        if a.paths_only:
            if a.samples < 1:
                raise CalibrationError(f"--samples {a.samples}: at least one sample")
            if a.block is not None and a.block < 1:
                raise CalibrationError(f"--block {a.block}: a positive block side")
            sizes = parse_sizes(a.sizes) if a.sizes is not None else list(PATH_SIZES)
            opts = {"block": a.block} if a.block is not None else None
            rules = list(PATH_RULES) if a.rules is None else a.rules.split(",")
            bad = [r for r in rules if r not in PATH_RULES]
            if bad or not rules:
                raise CalibrationError(f"--rules {a.rules}: one or more of {', '.join(PATH_RULES)}")
            remeasure_paths(a.out or user_calibration_path(), samples=a.samples, sizes=sizes,
                            lazy_options=opts, rules=rules)
            return 0
        if a.precision_only:
            remeasure_precision(a.out or user_calibration_path(), samples=max(2, a.samples))
            return 0
        if a.stops_only:
            remeasure_stops(a.out or user_calibration_path(), samples=a.samples)
            return 0
        if a.units_only:
            remeasure_units(a.out or user_calibration_path(), passes=a.passes)
            return 0
        calibrate_here(a.out, samples=a.samples, passes=a.passes)
    except CalibrationError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
