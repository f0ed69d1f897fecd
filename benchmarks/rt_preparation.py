"""What counting n from the end of the preparation changes in chi_dis(Delta n_max) of random_thresholds.

    python -m benchmarks.rt_preparation [--samples 1000 500] [--M 0.7 0.8 ...] [--procs 2] [--json out.json]
                                        [--check-tree DIR]

random_thresholds (2D, R = 0.45) relaxes an unstable start at gamma = 0 before loading. Since revision 2
the marks "yielded at least once" are reset when that relaxation ends (hpcepm/model/observables.py, "n from
loading"), so n(gamma) and Delta n_max measure the yields of the AQS loading only. The old rule (revision
1) kept the preparation's yields in n. Both are run here on the same seeds (the job convention, entropy
RT_SEED): the old rule by the same engine with Recorder.reset_marks made a no-op, which is exactly the code
before the change (--check-tree DIR compares it, seed by seed, with a copy of that code, e.g.
`git archive <commit> | tar -x -C DIR`). Per (L, M): chi_dis = N Var(Delta n_max) old and new, with
bootstrap errors (the difference paired: same resamples), <Delta n_max>, the fraction of samples whose start
relaxed, and <gamma at Delta n_max>; per L, the peak of chi_dis against M under each rule (grid argmax and
the vertex of the parabola in x = 1/M through it and its neighbours).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import subprocess
import sys
from collections.abc import Iterator

import numpy as np

RT_SEED = 17_4_2026
R_FIXED = 0.45
SIZES = (32, 64)
M_GRID = (0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.8, 2.0)
BOOT = 1000


@contextlib.contextmanager
def old_rule() -> Iterator[None]:
    """The engine with the preparation's marks kept in n (random_thresholds revision 1)."""
    from hpcepm.model.observables import Recorder

    keep = Recorder.reset_marks
    Recorder.reset_marks = lambda self: None  # type: ignore[method-assign]
    try:
        yield
    finally:
        Recorder.reset_marks = keep  # type: ignore[method-assign]


def _params(L: int, M: float):
    from hpcepm.model.sample import SampleParams

    return SampleParams(dim=2, L=L, R=R_FIXED, variant="random_thresholds", M=M, gamma_max=2.0, dgamma=0.01)


def one(args: tuple[int, float, int]) -> tuple[float, float, float, float, float]:
    """(dn_max new, its gamma, dn_max old, its gamma, dn_initial) of one seed."""
    from hpcepm.job.tasks import make_task
    from hpcepm.model.engine import run

    L, M, s = args
    p = _params(L, M)
    seed = make_task(p, RT_SEED, s).seed
    new = run(p, seed)
    with old_rule():
        old = run(p, seed)
    return new.dn_max, new.gamma_at_dn_max, old.dn_max, old.gamma_at_dn_max, new.dn_initial


def peak(Ms: np.ndarray, chi: np.ndarray) -> tuple[float, float]:
    """(grid argmax M, M of the vertex of the parabola in x = 1/M through the argmax and its neighbours;
    the argmax itself at an end of the grid)."""
    i = int(np.argmax(chi))
    if i == 0 or i == Ms.size - 1:
        return float(Ms[i]), float(Ms[i])
    x = 1.0 / Ms[i - 1:i + 2]
    a, b, _ = np.polyfit(x, chi[i - 1:i + 2], 2)
    return float(Ms[i]), float(1.0 / (-b / (2.0 * a))) if a < 0 else float(Ms[i])


def check_tree(tree: str, cases: list[tuple[int, float, int]]) -> int:
    """Seeds on which the emulated old rule differs from the code in `tree` (run with PYTHONPATH=tree)."""
    code = (  # self-contained: the tree's own benchmarks/ lacks this module
        "import json, sys\n"
        "from hpcepm.job.tasks import make_task\nfrom hpcepm.model.engine import run\n"
        "from hpcepm.model.sample import SampleParams\n"
        "out = []\n"
        "for L, M, s in json.loads(sys.argv[1]):\n"
        f"    p = SampleParams(dim=2, L=L, R={R_FIXED!r}, variant='random_thresholds', M=M, gamma_max=2.0,"
        " dgamma=0.01)\n"
        f"    r = run(p, make_task(p, {RT_SEED}, s).seed)\n"
        "    out.append([r.dn_max, r.gamma_at_dn_max, r.dn_initial])\n"
        "print(json.dumps(out))\n"
    )
    env = dict(os.environ, PYTHONPATH=tree)
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(cases)], env=env, check=True,
                          capture_output=True, text=True, cwd=tree)
    theirs = json.loads(proc.stdout)
    bad = 0
    for case, (dn, g, dn0) in zip(cases, theirs, strict=True):
        _, _, odn, og, ndn0 = one(case)
        bad += not (dn == odn and g == og and dn0 == ndn0)
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs=len(SIZES), default=[1000, 500],
                    help="samples per M at L = 32 and 64")
    ap.add_argument("--M", type=float, nargs="+", default=list(M_GRID))
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the table as JSON")
    ap.add_argument("--check-tree", default=None,
                    help="a copy of the code before the change: check the emulated old rule against it")
    a = ap.parse_args(argv)
    Ms = np.array(sorted(a.M))
    if a.check_tree:
        cases = [(L, float(M), s) for L in SIZES for M in (0.7, 0.9, 1.1) for s in range(4)]
        bad = check_tree(a.check_tree, cases)
        print(f"old rule emulated vs {a.check_tree}: {len(cases) - bad}/{len(cases)} seeds bitwise equal")
        if bad:
            return 1
    rows = []
    head = (f"{'M':>5} {'L':>3} {'n':>5} {'relaxed':>7} {'chi_old':>13} {'chi_new':>13} {'new-old':>13} "
            f"{'<dn>_old':>8} {'<dn>_new':>8} {'<g>_old':>7} {'<g>_new':>7}")
    print(head)
    rng = np.random.default_rng(0)
    with mp.get_context("fork").Pool(a.procs) as pool:
        for L, n in zip(SIZES, a.samples, strict=True):
            N = L * L
            for M in Ms:
                res = np.array(pool.map(one, [(L, float(M), s) for s in range(n)], chunksize=8))
                new, gnew, old, gold, dn0 = res.T
                idx = rng.integers(0, n, size=(BOOT, n))
                bn, bo = N * new[idx].var(axis=1, ddof=1), N * old[idx].var(axis=1, ddof=1)
                row = {"M": float(M), "L": L, "n": n, "relaxed": float(np.mean(dn0 > 0)),
                       "chi_old": N * float(old.var(ddof=1)), "chi_old_err": float(bo.std()),
                       "chi_new": N * float(new.var(ddof=1)), "chi_new_err": float(bn.std()),
                       "diff_err": float((bn - bo).std()),
                       "dn_old": float(old.mean()), "dn_new": float(new.mean()),
                       "g_old": float(gold.mean()), "g_new": float(gnew.mean())}
                rows.append(row)
                print(f"{M:>5.2f} {L:>3} {n:>5} {row['relaxed']:>7.2f} "
                      f"{row['chi_old']:>7.2f}+-{row['chi_old_err']:<4.2f} "
                      f"{row['chi_new']:>7.2f}+-{row['chi_new_err']:<4.2f} "
                      f"{row['chi_new'] - row['chi_old']:>+7.2f}+-{row['diff_err']:<4.2f} "
                      f"{row['dn_old']:>8.4f} {row['dn_new']:>8.4f} {row['g_old']:>7.3f} "
                      f"{row['g_new']:>7.3f}", flush=True)
    print(f"\n{'L':>3} {'peak M old (argmax, vertex)':>28} {'peak M new (argmax, vertex)':>28}")
    peaks = []
    for L in SIZES:
        sel = [r for r in rows if r["L"] == L]
        po = peak(Ms, np.array([r["chi_old"] for r in sel]))
        pn = peak(Ms, np.array([r["chi_new"] for r in sel]))
        peaks.append({"L": L, "old": po, "new": pn})
        print(f"{L:>3} {po[0]:>18.2f}, {po[1]:>7.3f} {pn[0]:>18.2f}, {pn[1]:>7.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "peaks": peaks}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
