"""Measuring a calibration on this machine: the engine runs, unit times, slow-down and precision ratios
that plan/calibrate.py's sources are made of.

`calibrate_here` makes a new one: the unit times (units.measure_table) on every lattice the paper's jobs
use, the bandwidth slow-down with all cores busy, the resident size of an idle worker, and engine runs
at small L (2D L <= 256, 3D L <= 32 by default: about a minute of CPU) recorded at several strains, so
that one run gives the counts at every gamma_max up to its own. `remeasure_units`, `remeasure_stops`
`remeasure_precision` and `remeasure_paths` measure one part again and keep the rest of a saved
calibration (`python -m hpcepm.plan.calibrate --units-only / --stops-only / --precision-only /
--paths-only`). `calibrate_here` does not time the lazy engine path (its ratio needs eager runs of the
lazy sizes, minutes per sample): --paths-only does.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..model import paths as engine_paths
from ..model import stops, variants
from ..model.paths import EAGER, LAZY
from ..model.precisions import DEFAULT as BASE_PRECISION
from ..model.precisions import NAMES as PRECISION_NAMES
from .calibrate import PACKAGED, user_calibration_path
from .costmodel import PATH_SE_ONE, CalibrationError, CostModel, build
from .counts import COUNTS, Point
from .machinefit import COUNTS_ONLY

CALIBRATION_SEED = 20240601


PROFILE_GAMMAS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)


ENGINE_SHAPES = {2: (32, 64, 128, 256), 3: (8, 12, 16, 24, 32)}


ENGINE_X = (0.1, 0.2, 0.3, 0.4, 0.55, 0.7)


PRECISION_SHAPES = {2: (64, 128, 256, 512), 3: (16, 24, 32, 48)}


PRECISION_X, PRECISION_GAMMA = 0.3, 0.6  # near the peak, through the yield: sparse and FFT steps both


UNIT_SHAPES = {
    2: (16, 32, 64, 128, 256, 512, 1024, 2048, 4096),
    3: (8, 12, 16, 24, 32, 48, 64, 80, 96, 104, 128, 164),
}


SLOWDOWN_SHAPES = {2: (256, 1024, 4096), 3: (32, 64, 164)}


def profile_run(
    dim: int,
    L: int,
    x: float,
    sample: int,
    gammas: Sequence[float],
    variant: str = variants.DEFAULT,
    threads: int = 1,
    stop: str = stops.FULL_RUN,
    precision: str = BASE_PRECISION,
    path: str | None = None,
    lazy_options: dict | None = None,
) -> list[dict[str, Any]]:
    """One engine sample advanced through `gammas`: its cumulative counters (sparse_events among them: the
    engine counts the events of its sparse steps) and CPU/wall seconds at each. With stop dn_final the
    sample may end before a strain of `gammas`: the later records repeat its final counts. `path`: the
    engine path, forced ('eager', 'lazy'; None: the lattice's default), `lazy_options` the lazy path's
    (Simulation's)."""
    from ..model.engine import Simulation
    from ..model.sample import SampleParams

    v = variants.get(variant)  # x is the control value: M at the variant's fixed R, or R
    params = SampleParams(
        dim=dim,
        L=L,
        R=v.fixed_R if v.uses_M else x,
        variant=variant,
        M=x if v.uses_M else None,
        gamma_max=max(gammas),
        dgamma=min(0.01, min(gammas)),
        threads=threads,
        stop=stop,
        precision=precision,
    )
    seed = np.random.SeedSequence(CALIBRATION_SEED, spawn_key=(dim, L, int(round(x * 1e9)), sample))
    sim = Simulation(params, seed, path=path, lazy_options=lazy_options)
    out = []
    cpu = wall = 0.0
    for g in sorted(gammas):
        c0, w0 = time.process_time(), time.perf_counter()
        sim.advance(g)
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        out.append({"gamma": g, "cpu": cpu, "wall": wall, **{c: int(sim.rec.counters[c]) for c in COUNTS}})
    return out


def engine_points(
    shapes: dict[int, Sequence[int]] = ENGINE_SHAPES,
    xs: Sequence[float] = ENGINE_X,
    samples: int = 2,
    gammas: Sequence[float] = PROFILE_GAMMAS,
    variant: str = variants.DEFAULT,
    threads: int = 1,
    log: Callable[[str], None] | None = None,
    rules: Sequence[str] = stops.NAMES,
) -> list[Point]:
    """Calibration points from engine runs on this machine (one warm-up run per shape first, so that
    kernel, FFT plan and plane table are built before anything is timed, as in a campaign worker), on
    the eager path at every L (the cost model's terms are the eager path's; the lazy path is priced by
    the `paths` table, measure_paths). For
    each stop rule other than gamma_max, the same seeds are run again with it to max(gammas): one point
    per (D, L, x) at that strain, whose counts average over the stop strains of its samples."""
    from ..model.engine import warm_up

    warm_up()
    pts = []
    for dim, Ls in sorted(shapes.items()):
        for L in Ls:
            profile_run(dim, L, xs[len(xs) // 2], 10**6, (min(gammas),), variant, threads,
                        path=EAGER)  # builds caches
            t0 = time.perf_counter()
            for x in xs:
                runs = ([profile_run(dim, L, x, s, gammas, variant, threads, path=EAGER)
                         for s in range(samples)]
                        if stops.FULL_RUN in rules else [])
                for k, g in enumerate(sorted(gammas) if runs else ()):
                    pts.append(_mean_point([r[k] for r in runs], variant, dim, L, x, g, threads, "engine"))
                for rule in (r for r in rules if r != stops.FULL_RUN):
                    ends = [profile_run(dim, L, x, s, (max(gammas),), variant, threads, rule, path=EAGER)[-1]
                            for s in range(samples)]
                    pts.append(_mean_point(ends, variant, dim, L, x, max(gammas), threads, "engine", rule))
            if log:
                log(
                    f"engine runs D={dim} L={L}: {len(xs)} x {samples} samples to gamma {max(gammas):g} "
                    f"in {time.perf_counter() - t0:.1f} s"
                )
    return pts


def _mean_point(records: Sequence[dict[str, Any]], variant: str, dim: int, L: int, x: float, gamma: float,
                threads: int, source: str, stop: str = stops.FULL_RUN, path: str = EAGER) -> Point:
    """The Point of profile_run records of one (D, L, x, gamma, rule), one per seed: their mean counts and
    the mean and sample standard deviation of their CPU seconds (wall seconds with several threads)."""
    ts = np.array([r["cpu" if threads == 1 else "wall"] for r in records])
    return Point(variant, dim, L, x, gamma, threads, len(records),
                 {c: float(np.mean([r[c] for r in records])) for c in COUNTS},
                 float(ts.mean()), float(ts.std(ddof=1)) if len(records) > 1 else 0.0, source, stop, path)


def baseline_rss() -> int:
    """Resident bytes of a fresh worker-like process (the campaign's imports, MPI, warm_up), measured in a
    subprocess so that this process's own arrays do not count."""
    import subprocess
    import sys

    code = (
        "import hpcepm.campaign.scheduler, h5py\n"
        "from mpi4py import MPI\n"
        "from hpcepm.model.engine import warm_up\nwarm_up()\n"
        "print([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise CalibrationError(f"could not measure the baseline resident size: {r.stderr.strip()[-300:]}")
    return int(r.stdout.strip().splitlines()[-1]) * 1024


def machine_meta() -> dict[str, Any]:
    from ..results import provenance

    cpu = ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = open("/proc/loadavg").read().split()[:3]
    except OSError:
        load = []
    return {
        "host": platform.node(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "loadavg": load,
        "date": provenance.utc_now(),
        "hpcepm": provenance.versions().get("hpcepm", ""),
        "git_commit": provenance.git_commit(),
    }


def calibrate_here(
    out: str | Path | None = None,
    *,
    engine_shapes: dict[int, Sequence[int]] = ENGINE_SHAPES,
    xs: Sequence[float] = ENGINE_X,
    samples: int = 2,
    unit_shapes=UNIT_SHAPES,
    slowdown_shapes=SLOWDOWN_SHAPES,
    threads: Sequence[int] = (1,),
    passes: int = 2,
    precision_shapes: dict[int, Sequence[int]] = PRECISION_SHAPES,
    log: Callable[[str], None] | None = print,
) -> tuple[CostModel, Path]:
    """Measure everything on this machine (module docstring), save it to `out` (default: the user
    calibration path) and return (model, path)."""
    from ..model.engine import warm_up
    from .units import measure_table, slowdown

    warm_up()
    meta = machine_meta()
    t0 = time.perf_counter()
    units = {}
    for th in threads:
        units[str(th)] = measure_table(
            [(d, L) for d, Ls in unit_shapes.items() for L in Ls], th, passes=passes, log=log
        )
    slow = slowdown([(d, L) for d, Ls in slowdown_shapes.items() for L in Ls], log=log)
    pts = engine_points(engine_shapes, xs, samples, log=log)
    prec = measure_precision(precision_shapes, samples=max(2, samples), log=log)
    meta["baseline_rss"] = baseline_rss()
    meta["calibration_s"] = round(time.perf_counter() - t0, 1)
    adopted, how = packaged_count_points()
    if adopted:
        pts += adopted
        meta["counts_measured"] = how | {"adopted_from": "the packaged calibration (counts are those of any "
                                         "machine)"}
    try:
        meta["loadavg_after"] = open("/proc/loadavg").read().split()[:3]
    except OSError:
        pass
    model = build(pts, units, slow, meta, precision=prec)
    path = Path(out) if out is not None else user_calibration_path()
    model.save(path)
    if log:
        log(f"calibration saved to {path} ({meta['calibration_s']} s)")
    return model, path


def packaged_count_points() -> tuple[list[Point], dict[str, Any]]:
    """(the packaged calibration's count points (COUNTS_ONLY, count_points), its meta.counts_measured): the
    dynamics is deterministic and the same on every machine and engine path, so a calibration measured
    elsewhere adopts them rather than spending the hour they cost (calibrate_here); ([], {}) where the
    package has none."""
    if not PACKAGED.is_file():
        return [], {}
    m = CostModel.load(PACKAGED)
    return [p for p in m.points if p.source == COUNTS_ONLY], dict(m.meta.get("counts_measured") or {})


def remeasure_stops(path: str | Path, samples: int = 8, rules: Sequence[str] = stops.EARLY,
                    log: Callable[[str], None] | None = print) -> CostModel:
    """Run the engine points of the stop rules `rules` again (on the full points' shapes and x values), with
    full runs of the two largest L as their timing reference, and refit, keeping everything else of the
    calibration at `path`. Saved over `path`."""
    old = CostModel.load(path)
    keep = [p for p in old.points if p.source == COUNTS_ONLY
            or (p.stop == stops.FULL_RUN and not p.source.startswith("engine:"))]
    eng = [p for p in keep if p.source == "engine"]
    shapes: dict[int, list[int]] = {}
    for p in eng:
        shapes.setdefault(p.dim, [])
        if p.L not in shapes[p.dim]:
            shapes[p.dim].append(p.L)
    xs = sorted({p.x for p in eng})
    gammas = (max(p.gamma for p in eng),)
    pts = engine_points({d: sorted(Ls) for d, Ls in shapes.items()}, xs, samples, gammas, log=log,
                        rules=rules)
    # the full runs of the two largest L again, timed in this session: the stopped runs' time factor is
    # their ratio to these (this machine may not be the one of the saved full points)
    top = {d: sorted(Ls)[-2:] for d, Ls in shapes.items()}
    pts += engine_points(top, xs, max(2, samples // 4), gammas, log=log, rules=(stops.FULL_RUN,))
    tag = f"engine:stops-{machine_meta()['date'][:10]}"
    for p in pts:
        p.source = tag
    meta = dict(old.meta)
    meta["stops_measured"] = machine_meta() | {"samples": samples, "rules": list(rules)}
    model = build(keep + pts, old.units, old.slowdown, meta, precision=old.precision, paths=old.paths)
    model.save(path)
    return model


def measure_precision(
    shapes: dict[int, Sequence[int]] = PRECISION_SHAPES,
    x: float = PRECISION_X,
    gamma: float = PRECISION_GAMMA,
    samples: int = 3,
    precisions: Sequence[str] = tuple(p for p in PRECISION_NAMES if p != BASE_PRECISION),
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The `precision` table of CostModel (costmodel's docstring): per (D, L), `samples` seeds run to
    `gamma` in float64 and in each other precision, alternately (so that a drift of the machine's speed
    enters both), after one untimed run per shape and precision that builds kernel, FFT plan and caches.
    float32 runs other avalanche sequences of the same statistics (its own event counts), so the ratio is
    taken per event, the unit most of a sample's time scales with (both on the eager path, which float32
    always runs: the lazy path is priced by its own ratio, measure_paths): factor = (sum t / sum events of the
    other precision) / (the same of float64), rel_se = the standard error of the per-seed ratios of
    t / events relative to their mean."""
    table: dict[str, Any] = {pr: {} for pr in precisions}
    for dim, Ls in sorted(shapes.items()):
        for pr in precisions:
            table[pr][str(dim)] = {"L": [], "factor": [], "rel_se": []}
        for L in sorted(Ls):
            for pr in (BASE_PRECISION, *precisions):
                profile_run(dim, L, x, 10**6, (min(0.05, gamma),), precision=pr, path=EAGER)
            t = {pr: [] for pr in (BASE_PRECISION, *precisions)}
            ev = {pr: [] for pr in t}
            for s in range(samples):
                for pr in t:
                    end = profile_run(dim, L, x, s, (gamma,), precision=pr, path=EAGER)[-1]
                    t[pr].append(end["cpu"])
                    ev[pr].append(max(1, end["events"]))
            for pr in precisions:
                per = {q: np.array(t[q]) / np.array(ev[q]) for q in (pr, BASE_PRECISION)}
                ratios = per[pr] / per[BASE_PRECISION]
                row = table[pr][str(dim)]
                row["L"].append(L)
                row["factor"].append(float((np.sum(t[pr]) / np.sum(ev[pr]))
                                           / (np.sum(t[BASE_PRECISION]) / np.sum(ev[BASE_PRECISION]))))
                se = float(ratios.std(ddof=1) / math.sqrt(samples) / ratios.mean()) if samples > 1 else 0.1
                row["rel_se"].append(se)
                if log:
                    log(f"precision D={dim} L={L}: {pr} / {BASE_PRECISION} = {row['factor'][-1]:.3f} "
                        f"(+- {se:.3f}), {BASE_PRECISION} {np.mean(t[BASE_PRECISION]):.3g} s per sample")
    return table


def remeasure_precision(path: str | Path, samples: int = 3, log: Callable[[str], None] | None = print
                        ) -> CostModel:
    """Measure the precision table again (measure_precision), keeping everything else of the calibration
    at `path`. Saved over `path`."""
    from ..model.engine import warm_up

    warm_up()
    old = CostModel.load(path)
    meta = dict(old.meta)
    meta["precision_measured"] = machine_meta() | {"samples": samples, "x": PRECISION_X,
                                                   "gamma": PRECISION_GAMMA}
    table = measure_precision(samples=samples, log=log)
    model = build(old.points, old.units, old.slowdown, meta, precision=table, paths=old.paths)
    model.save(path)
    return model


def remeasure_units(
    path: str | Path, passes: int = 2, log: Callable[[str], None] | None = print
) -> CostModel:
    """Measure the unit-time table again and refit on the saved engine points (which do not depend on
    it); the slow-down and baseline are kept. Saved over `path`."""
    from ..model.engine import warm_up
    from .units import measure_table

    warm_up()
    old = CostModel.load(path)
    meta = dict(old.meta)
    meta["units_measured"] = machine_meta()
    units = {
        th: measure_table(
            [(int(d), L) for d, tab in old.units[th].items() for L in tab["L"]],
            int(th),
            passes=passes,
            log=log,
        )
        for th in old.units
    }
    meta["units_measured"]["loadavg_after"] = machine_meta()["loadavg"]
    model = build(old.points, units, old.slowdown, meta, precision=old.precision, paths=old.paths)
    model.save(path)
    return model


# The lazy path's ratio: at the sizes where it is the default (paths.LAZY_MIN_L) and the next ones.
PATH_SIZES: tuple[tuple[int, int], ...] = ((2, 1024), (2, 2048), (3, 48), (3, 64), (3, 96))
PATH_RULES: tuple[str, ...] = tuple(r for r in stops.NAMES if r != stops.FULL_RUN) + (stops.FULL_RUN,)
PATH_GAMMA = 2.0  # the paper jobs' gamma_max


def path_x(dim: int, L: int) -> float:
    """R of the path ratio's runs: the paper's R_c(N) (analysis/paper.py) at N = L^dim, to 0.01."""
    from ..analysis import paper

    pap = paper.for_variant(variants.DEFAULT)
    if pap is None or dim not in pap.dims:
        raise CalibrationError(f"no paper R_c(N) for the {variants.DEFAULT} variant in D={dim}")
    return round(float(pap.dims[dim].rc(float(L) ** dim)), 2)


def check_path_sizes(sizes: Sequence[tuple[int, int]], lazy_options: dict | None = None) -> None:
    """CalibrationError naming the first (D, L) of `sizes` that the lazy path cannot run (paths.lazy_refusal,
    with lazy_options' block side), a repeated one, or one whose R (path_x) is not > 0."""
    block = (lazy_options or {}).get("block")
    seen = set()
    for dim, L in sizes:
        if dim not in engine_paths.BLOCK_SIDE:
            raise CalibrationError(f"--sizes {dim}:{L}: the dimension must be 2 or 3")
        why = engine_paths.lazy_refusal(dim, L, BASE_PRECISION, block)
        if why:
            raise CalibrationError(f"--sizes {dim}:{L}: the lazy path cannot run it: {why}")
        if (dim, L) in seen:
            raise CalibrationError(f"--sizes {dim}:{L} given twice")
        if path_x(dim, L) <= 0:
            raise CalibrationError(f"--sizes {dim}:{L}: the paper's R_c(N) there is {path_x(dim, L):g}, not "
                                   "a disorder (too small a lattice)")
        seen.add((dim, L))


def measure_paths(
    sizes: Sequence[tuple[int, int]] = PATH_SIZES,
    samples: int = 2,
    rules: Sequence[str] = PATH_RULES,
    gamma: float = PATH_GAMMA,
    lazy_options: dict | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The `paths` table of CostModel (costmodel's docstring, "Engine path"): per (D, L) and stop rule,
    `samples` seeds run to `gamma` at R = path_x(D, L) on the eager and on the lazy path, alternately (so
    that a drift of the machine's speed enters both), both forced (Simulation's path), after one untimed
    short run per shape and path that builds kernel, FFT plan and caches. The two paths run the same
    dynamics, so the counters of each pair must be equal (CalibrationError if not) and the ratio is one of
    times: factor = sum t(lazy) / sum t(eager), rel_se = the standard error of the per-seed ratios
    relative to their mean (PATH_SE_ONE for one seed)."""
    if samples < 1:
        raise CalibrationError(f"--samples {samples}: at least one sample")
    check_path_sizes(sizes, lazy_options)
    table: dict[str, Any] = {}
    for dim, L in sorted(sizes):
        x = path_x(dim, L)
        for p in (EAGER, LAZY):
            profile_run(dim, L, x, 10**6, (0.02,), path=p, lazy_options=lazy_options if p == LAZY else None)
        for rule in rules:
            t: dict[str, list[float]] = {EAGER: [], LAZY: []}
            for s in range(samples):
                ends = {}
                for p in (EAGER, LAZY):
                    ends[p] = profile_run(dim, L, x, s, (gamma,), stop=rule, path=p,
                                          lazy_options=lazy_options if p == LAZY else None)[-1]
                    t[p].append(ends[p]["cpu"])
                diff = [c for c in COUNTS if ends[EAGER][c] != ends[LAZY][c]]
                if diff:
                    raise CalibrationError(
                        f"D={dim} L={L} R={x:g} seed {s}, stop {rule}: the lazy path's counters differ from "
                        "the eager path's ("
                        + ", ".join(f"{c} {ends[LAZY][c]} vs {ends[EAGER][c]}" for c in diff) + ")")
            ratios = np.array(t[LAZY]) / np.array(t[EAGER])
            row = table.setdefault(str(dim), {}).setdefault(rule, {"L": [], "factor": [], "rel_se": []})
            row["L"].append(L)
            row["factor"].append(float(np.sum(t[LAZY]) / np.sum(t[EAGER])))
            se = (float(ratios.std(ddof=1) / math.sqrt(samples) / ratios.mean()) if samples > 1
                  else PATH_SE_ONE)
            row["rel_se"].append(se)
            if log:
                log(f"paths D={dim} L={L} R={x:g} stop {rule}: lazy / eager = {row['factor'][-1]:.3f} "
                    f"(+- {se:.3f}), eager {np.mean(t[EAGER]):.3g} s, lazy {np.mean(t[LAZY]):.3g} s per "
                    "sample")
    return table


def remeasure_paths(path: str | Path, samples: int = 2, sizes: Sequence[tuple[int, int]] = PATH_SIZES,
                    lazy_options: dict | None = None, log: Callable[[str], None] | None = print,
                    rules: Sequence[str] = PATH_RULES) -> CostModel:
    """Measure the paths table again (measure_paths) for `rules` at `sizes`, keeping everything else of the
    calibration at `path` as it is: the measured (D, rule, L) entries replace theirs, every other entry of
    the table stays (another rule's, or another size's of the same rule), so one expensive size can be
    added alone. meta.paths_measured: this measurement (its rules and sizes), and under "earlier" those
    before it that still hold an entry. The sizes are checked and the calibration read before anything
    runs. Saved over `path`."""
    from ..model.engine import warm_up

    old = CostModel.load(path)
    check_path_sizes(sizes, lazy_options)
    warm_up()
    meta = dict(old.meta)
    new = measure_paths(sizes, samples, rules=rules, lazy_options=lazy_options, log=log)
    entries = {(d, r, L): (f, se) for d, by_rule in (old.paths or {}).items() for r, row in by_rule.items()
               for L, f, se in zip(row["L"], row["factor"], row["rel_se"], strict=True)}
    for d, by_rule in new.items():
        for r, row in by_rule.items():
            for L, f, se in zip(row["L"], row["factor"], row["rel_se"], strict=True):
                entries[(d, r, L)] = (f, se)
    table: dict[str, Any] = {}
    for (d, r, L), (f, se) in sorted(entries.items()):
        row = table.setdefault(d, {}).setdefault(r, {"L": [], "factor": [], "rel_se": []})
        row["L"].append(L)
        row["factor"].append(f)
        row["rel_se"].append(se)
    measured = machine_meta() | {
        "samples": samples, "seeds": f"profile_run samples 0..{samples - 1}", "gamma": PATH_GAMMA,
        "R": "the paper's R_c(N), to 0.01", "sizes": [f"{d}:{L}" for d, L in sizes], "rules": sorted(rules),
        **({"lazy_options": dict(lazy_options)} if lazy_options else {})}
    meta["paths_measured"] = measured | _earlier_paths(meta.get("paths_measured"), entries, rules, sizes)
    # no refit: the ratio enters no fit of the saved calibration (its points are eager engine runs), so
    # every other value stays as it was, to the bit
    old.paths, old.meta = table, meta
    old.save(path)
    return old


def _earlier_paths(before: Any, entries: dict, rules: Sequence[str], sizes: Sequence[tuple[int, int]]
                   ) -> dict[str, Any]:
    """{"earlier": [...]}: the measurements before this one (`before`, meta.paths_measured: its own record
    and its "earlier" ones, a list, or one per rule as written before the table was merged per size) that
    still hold an entry of the table: one (rule, D:L) of theirs this measurement did not redo."""
    if not isinstance(before, dict):
        return {}
    prev = before.get("earlier") or []
    prev = list(prev.values()) if isinstance(prev, dict) else list(prev)
    own = {k: v for k, v in before.items() if k not in ("earlier", "rules_kept_from_before")}
    redone = {(r, f"{d}:{L}") for r in rules for d, L in sizes}
    held = {(r, f"{d}:{L}") for (d, r, L) in entries}
    keep = [m for m in [own, *prev]
            if {(r, z) for r in m.get("rules", []) for z in m.get("sizes", [])} & held - redone]
    return {"earlier": keep} if keep else {}


# The count points: the counts of the lattices the paper jobs spend their time on, where the fit of small
# engine runs alone would extrapolate 64-256x in N (its stopped counts near R_c(N), which moves with N, were
# 4-5x too high at 2D L = 1024 and 2048). (D, L): (stop rules, x values); the full runs stop at the sizes
# where a run to gamma_max still takes about a minute on the lazy path.
# Near R_c(N) (2D: 0.24 / 0.26 / 0.28 at L = 512 / 1024 / 2048) the stopped counts change steeply with R,
# hence the denser values there.
COUNT_RUNS: dict[tuple[int, int], tuple[tuple[str, ...], tuple[float, ...]]] = {
    (2, 512): (stops.NAMES, (0.2, 0.24, 0.3, 0.4, 0.55)),
    (2, 1024): (stops.NAMES, (0.2, 0.24, 0.26, 0.28, 0.3, 0.4, 0.55)),
    (2, 2048): (stops.EARLY, (0.2, 0.26, 0.28, 0.3, 0.4)),
    (3, 48): (stops.NAMES, (0.2, 0.3, 0.4, 0.55, 0.7)),
    (3, 64): (stops.NAMES, (0.2, 0.3, 0.4, 0.55, 0.7)),
    (3, 96): (stops.EARLY, (0.3, 0.4, 0.55)),
}


def count_points(
    runs: dict[tuple[int, int], tuple[Sequence[str], Sequence[float]]] = COUNT_RUNS,
    samples: int = 2,
    gammas: Sequence[float] = PROFILE_GAMMAS,
    log: Callable[[str], None] | None = None,
) -> list[Point]:
    """Points of source COUNTS_ONLY (machinefit): per (D, L) of `runs`, its stop rules and x values,
    `samples` seeds stopped by each early rule (one point at max(gammas)) and ceil(samples / 2) run to
    max(gammas) (one point per strain of `gammas`), on the lattice's default engine path (the lazy one
    from paths.LAZY_MIN_L: its counters are the eager path's, classified the same way). Their counts join
    the counts fits (the three largest L of each fit are then these); their times (Point.t, the path's
    CPU seconds) enter no time fit."""
    from ..model.engine import warm_up

    warm_up()
    pts = []
    for (dim, L), (rules, xs) in sorted(runs.items()):
        path = engine_paths.default_path(dim, L, BASE_PRECISION)
        t0 = time.perf_counter()
        profile_run(dim, L, xs[0], 10**6, (0.02,))  # kernel, FFT plan, lazy tables: untimed
        for x in xs:
            for rule in rules:
                if rule == stops.FULL_RUN:
                    runs_ = [profile_run(dim, L, x, s, gammas) for s in range(-(-samples // 2))]
                    pts += [_mean_point([r[k] for r in runs_], variants.DEFAULT, dim, L, x, g, 1, COUNTS_ONLY,
                                        rule, path) for k, g in enumerate(sorted(gammas))]
                else:
                    ends = [profile_run(dim, L, x, s, (max(gammas),), stop=rule)[-1] for s in range(samples)]
                    pts.append(_mean_point(ends, variants.DEFAULT, dim, L, x, max(gammas), 1, COUNTS_ONLY,
                                           rule, path))
                if log:
                    log(f"counts D={dim} L={L} x={x:g} stop {rule} ({path} path): "
                        f"{time.perf_counter() - t0:.0f} s so far")
    return pts


def parse_count_sizes(text: str | None, xs: str | None = None
                      ) -> dict[tuple[int, int], tuple[tuple[str, ...], tuple[float, ...]]]:
    """--sizes and --x of --counts-only: a subset of COUNT_RUNS' (D, L) (all of them without --sizes), each
    with its rules and those of its x values in --x (all without it; a size with none of them is left
    out); CalibrationError naming a size that is not there, an x that is none of the sizes', or an x that
    is not a number."""
    from .calibrate import parse_sizes

    keys = parse_sizes(text) if text is not None else list(COUNT_RUNS)
    want = None
    if xs is not None:
        try:
            want = [float(v) for v in xs.split(",")]
        except ValueError:
            raise CalibrationError(f"--x {xs}: numbers separated by commas (e.g. 0.24,0.26)") from None
    out = {}
    for key in keys:
        if key not in COUNT_RUNS:
            raise CalibrationError(f"--sizes {key[0]}:{key[1]}: not one of the count sizes "
                                   + ",".join(f"{d}:{L}" for d, L in COUNT_RUNS))
        rules, have = COUNT_RUNS[key]
        if want is None:
            out[key] = (rules, have)
            continue
        sel = tuple(v for v in have if any(abs(v - w) < 1e-9 for w in want))
        if sel:
            out[key] = (rules, sel)
    if want is not None:
        every = {round(v, 9) for key in keys for v in COUNT_RUNS[key][1]}
        bad = [v for v in want if round(v, 9) not in every]
        if bad:
            raise CalibrationError(f"--x {bad[0]:g}: none of the x values of the sizes ("
                                   + ", ".join(f"{v:g}" for v in sorted(every)) + ")")
    return out


def remeasure_counts(path: str | Path, samples: int = 2,
                     runs: dict[tuple[int, int], tuple[Sequence[str], Sequence[float]]] = COUNT_RUNS,
                     log: Callable[[str], None] | None = print) -> CostModel:
    """Run the count points (count_points) of `runs` again and refit, keeping every other point of the
    calibration at `path` (count points of other sizes, x values or rules included: a measured (D, L, x,
    rule) replaces its own points only). Saved over `path`."""
    old = CostModel.load(path)
    new = count_points(runs, samples, log=log)
    redone = {(p.dim, p.L, round(p.x, 9), p.stop) for p in new}
    keep = [p for p in old.points
            if not (p.source == COUNTS_ONLY and (p.dim, p.L, round(p.x, 9), p.stop) in redone)]
    meta = dict(old.meta)
    before = dict(meta.get("counts_measured") or {})
    sizes = sorted(set(before.get("sizes", [])) | {f"{d}:{L}" for d, L in runs})
    meta["counts_measured"] = machine_meta() | {"samples": samples, "sizes": sizes}
    model = build(keep + new, old.units, old.slowdown, meta, precision=old.precision, paths=old.paths)
    model.save(path)
    return model
