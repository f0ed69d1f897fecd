"""The lazy path against the eager path: CPU seconds per sample, same seeds (issue 25's benchmark).

    python -m benchmarks.lazy_engine                       2D L 512, 1024, 2048; 3D L 48, 64, 96; one
                                                           sample each, stop dn_final near R_c (~25 min)
    python -m benchmarks.lazy_engine --full 2:1024,3:64    also one run to gamma_max 2 at those sizes
    python -m benchmarks.lazy_engine --sizes 2:4096 --samples 1 --lazy-only
    python -m benchmarks.lazy_engine --quick               2D L 128, 3D L 32 forced lazy (seconds)
    python -m benchmarks.lazy_engine --json out.json       every row as JSON too
    python -m benchmarks.lazy_engine --report a.json b.json   the README's markdown table of saved rows

Each sample is a task of jobs/paper-2d.yaml / paper-3d.yaml's seed (hpcepm.job.tasks.make_task, samples
0 .. K-1) at R = the paper's fit R_c(N) = 0.35 - 0.61 N^-0.14 (2D), 0.5 - 1.29 N^-0.15 (3D), rounded to
0.01, float64, one thread; the two paths of one sample run one after the other in this process, after
hpcepm.model.engine.warm_up (numba's code loaded, not compiled, in the timings). Columns:

    eager / lazy   process CPU seconds of Simulation.advance() on each path
    gain           eager / lazy
    same           the counters (triggers, steps, events, fft/sparse steps and events) and Delta n_max
                   equal, |gamma at Delta n_max| and max |sigma| on the grid within 1e-12
    flushes, synced   the lazy path's FFT flushes and segment syncs (steps; triggers)

The paper-size row (2D L = 4096) costs ~3 h on the eager path: --lazy-only runs the lazy path alone
and takes the eager time from the packaged cost model (hpcepm.plan), marked "model" in the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

RC_FIT = {2: (0.35, 0.61, 0.14), 3: (0.5, 1.29, 0.15)}
JOB_SEED = {2: 2204106832, 3: 2204106833}
DEFAULT_SIZES = "2:512,2:1024,2:2048,3:48,3:64,3:96"


def rc_fit(dim: int, L: int) -> float:
    a, b, c = RC_FIT[dim]
    return round(a - b * float(L) ** (-c * dim), 2)


def _sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for item in filter(None, text.split(",")):
        d, L = item.split(":")
        out.append((int(d), int(L)))
    return out


def run_one(dim: int, L: int, R: float, sample: int, stop: str, path: str, options: dict | None = None):
    from hpcepm.job.tasks import make_task
    from hpcepm.model.engine import Simulation
    from hpcepm.model.sample import SampleParams

    p = SampleParams(dim=dim, L=L, R=R, stop=stop)
    task = make_task(p, JOB_SEED[dim], sample)
    sim = Simulation(p, task.seed, path=path, lazy_options=options)
    c0 = time.process_time()
    sim.advance()
    cpu = time.process_time() - c0
    return sim.result(), cpu, (sim.lazy.stats if sim.lazy is not None else None)


def same(a, b) -> bool:
    return (a.counters == b.counters and a.dn_max == b.dn_max
            and abs(a.gamma_at_dn_max - b.gamma_at_dn_max) < 1e-12
            and bool(np.all(np.isnan(a.sigma) == np.isnan(b.sigma)))
            and float(np.nanmax(np.abs(a.sigma - b.sigma))) < 1e-12)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.lazy_engine", description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help="D:L,... (default %(default)s)")
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--full", default="", help="D:L,... also one run to gamma_max (stop gamma_max) there")
    ap.add_argument("--lazy-only", action="store_true", help="the lazy path alone, eager from the cost model")
    ap.add_argument("--quick", action="store_true", help="2D L 128, 3D L 32 forced lazy, seconds")
    ap.add_argument("--json", default=None)
    ap.add_argument("--report", nargs="+", default=None, metavar="JSON", help="markdown table of saved rows")
    args = ap.parse_args(argv)
    if args.report:
        rows = [r for f in args.report for r in json.load(open(f))["rows"]]
        print(report(rows))
        return 0
    from hpcepm.model.engine import warm_up

    warm_up()
    options = None
    if args.quick:
        sizes, full, options = [(2, 128), (3, 32)], [], {"block": 8}
    else:
        sizes, full = _sizes(args.sizes), _sizes(args.full)
    cases = [(d, L, "dn_final") for d, L in sizes] + [(d, L, "gamma_max") for d, L in full]
    rows = []
    print(f"{'D':>2} {'L':>5} {'R':>5} {'stop':>9} {'smp':>3} {'eager s':>9} {'lazy s':>9} {'gain':>6} "
          f"{'same':>5} {'flushes':>7} {'synced':>9} {'trig.sync':>9}", flush=True)
    for dim, L, stop in cases:
        R = rc_fit(dim, L)
        for k in range(args.samples):
            rl, tl, st = run_one(dim, L, R, k, stop, "lazy", options)
            if args.lazy_only:
                te, ok, src = _model_eager(dim, L, R, stop), None, "model"
            else:
                re_, te, _ = run_one(dim, L, R, k, stop, "eager")
                ok, src = same(re_, rl), "run"
            row = {"dim": dim, "L": L, "R": R, "stop": stop, "sample": k, "eager_s": te, "eager_from": src,
                   "lazy_s": tl, "gain": te / tl, "same": ok, "counters": rl.counters, "dn_max": rl.dn_max,
                   "gamma_at_dn_max": rl.gamma_at_dn_max, "lazy_stats": st}
            rows.append(row)
            flag = "-" if ok is None else ("yes" if ok else "NO")
            print(f"{dim:>2} {L:>5} {R:>5.2f} {stop:>9} {k:>3} {te:>9.2f}{'*' if src == 'model' else ' '}"
                  f"{tl:>9.2f} {te / tl:>6.2f} {flag:>5} {st['flushes']:>7} {st['synced']:>9} "
                  f"{st['trigger_synced']:>9}", flush=True)
    if any(r["eager_from"] == "model" for r in rows):
        print("* eager time from the packaged cost model (hpcepm.plan), not run")
    bad = [r for r in rows if r["same"] is False]
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows}, f, indent=1, default=float)
    if bad:
        print(f"{len(bad)} pair(s) with different dynamics", file=sys.stderr)
        return 1
    return 0


def report(rows: list[dict]) -> str:
    """The markdown table of benchmark rows (README)."""
    out = ["| D | L | R | stop | eager CPU s | lazy CPU s | gain | same dynamics | flushes | segment syncs |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        model = r["eager_from"] == "model"
        same_ = "-" if r["same"] is None else ("yes" if r["same"] else "NO")
        st = r["lazy_stats"]
        out.append(f"| {r['dim']} | {r['L']} | {r['R']:.2f} | {r['stop']} | {r['eager_s']:.3g}"
                   f"{' (cost model)' if model else ''} | {r['lazy_s']:.3g} | {r['gain']:.2f} | {same_} | "
                   f"{st['flushes']} | {st['synced'] + st['trigger_synced']} |")
    return "\n".join(out)


def _model_eager(dim: int, L: int, R: float, stop: str) -> float:
    """The packaged cost model's eager seconds per sample at (dim, L, R, stop), gamma_max 2: its lazy /
    eager ratio table left out (CostModel.path_factor is then 1)."""
    from hpcepm.plan.calibrate import PACKAGED
    from hpcepm.plan.costmodel import CostModel

    cm = CostModel.load(PACKAGED)
    cm.paths = {}
    return float(cm.predict(dim, L, R, 2.0, stop=stop).seconds)


if __name__ == "__main__":
    raise SystemExit(main())
