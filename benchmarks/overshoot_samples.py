"""How many full-curve samples the overshoot O(R), hence R_o, needs per size (jobs/paper-*.yaml high wings).

    python -m benchmarks.overshoot_samples [--samples 32] [--procs 2] [--json out.json]

R_o comes from the mean stress-strain curve only (hpcepm.analysis.overshoot): O = <D_i> with
D_i = sigma_i(gamma_k*) - <sigma_i>_plateau, SE(O) = s_D / sqrt(n), s_D the per-sample standard deviation
of D_i. A stress-strain curve self-averages, so s_D falls with L, and a large L reaches the standard error
of a small L with fewer samples. Per (D, L, R) of the table, `--samples` seeds are run to gamma_max 2
(every sample of a high wing runs full curves), s_D is measured with the analysis's own rule, and
s_D(L) = A L^(-a) is fitted per D over all R (log-log least squares; a is printed with the spread over R).
The samples a size L' needs for the standard error of the reference size L_ref with n_ref samples:

    n(L') = n_ref (s_D(L') / s_D(L_ref))^2 = n_ref (L' / L_ref)^(-2a)

Seeds: the job convention with entropy OVERSHOOT_SEED, which no pinned constant of the suite uses.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys

import numpy as np

OVERSHOOT_SEED = 16_2027
POINTS = {
    (2, 64): (0.36, 0.40, 0.44),
    (2, 128): (0.36, 0.40, 0.44),
    (2, 256): (0.36, 0.40, 0.44),
    (3, 16): (0.40, 0.45, 0.50),
    (3, 24): (0.40, 0.45, 0.50),
    (3, 32): (0.40, 0.45, 0.50),
}


def one(args: tuple[int, int, float, int]) -> np.ndarray:
    """sigma(gamma) on the grid of one seed, run to gamma_max."""
    from hpcepm.job.tasks import make_task
    from hpcepm.model.engine import run
    from hpcepm.model.sample import SampleParams

    dim, L, R, s = args
    p = SampleParams(dim=dim, L=L, R=R)
    return run(p, make_task(p, OVERSHOOT_SEED, s).seed).sigma


def fit_exponent(L: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """(a, A) of s = A L^(-a), least squares in log-log."""
    slope, icpt = np.polyfit(np.log(L), np.log(s), 1)
    return float(-slope), float(np.exp(icpt))


def main(argv: list[str] | None = None) -> int:
    from hpcepm.analysis.overshoot import overshoot

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the table as JSON")
    a = ap.parse_args(argv)
    rows = []
    print(f"{'D':>2} {'L':>4} {'R':>5} {'n':>4} {'O':>9} {'s_D':>9} {'s_D L^(D/2)':>11}")
    with mp.get_context("fork").Pool(a.procs) as pool:
        for (dim, L), Rs in POINTS.items():
            for R in Rs:
                curves = np.array(pool.map(one, [(dim, L, R, s) for s in range(a.samples)], chunksize=2))
                o = overshoot(curves)
                s_d = o.se * np.sqrt(curves.shape[0])
                rows.append({"D": dim, "L": L, "R": R, "n": curves.shape[0], "O": o.size, "s_D": s_d})
                print(f"{dim:>2} {L:>4} {R:>5.2f} {curves.shape[0]:>4} {o.size:>9.5f} {s_d:>9.5f} "
                      f"{s_d * L ** (dim / 2):>11.4f}", flush=True)
    fits = {}
    for dim in sorted({r["D"] for r in rows}):
        mine = [r for r in rows if r["D"] == dim]
        Ls = np.array([r["L"] for r in mine], float)
        sd = np.array([r["s_D"] for r in mine])
        a_all, _ = fit_exponent(Ls, sd)
        per_R = [fit_exponent(Ls[[r["R"] == R for r in mine]], sd[[r["R"] == R for r in mine]])[0]
                 for R in sorted({r["R"] for r in mine})]
        fits[dim] = {"a": a_all, "a_per_R": per_R}
        print(f"D={dim}: s_D ~ L^-a, a = {a_all:.3f} over all R (per R: "
              + ", ".join(f"{x:.3f}" for x in per_R) + f"); D/2 = {dim / 2}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "fits": {str(k): v for k, v in fits.items()}}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
