"""How often Delta sigma_max up to the dn_final stop equals the full run's (README, "Stop rules").

    python -m benchmarks.stop_dsig [--samples 200] [--procs 2] [--json out.json]

For every (D, L, R) of the table, `--samples` seeds are run to gamma_max with the avalanche list; the stop
point of the dn_final rule is found from that list (hpcepm.model.stops: the first AQS step with
jmax >= c - nmax, in integer line counts), and Delta sigma_max over the steps up to it is compared with the
full run's. Prints, per point: the fraction equal (bitwise), the mean gamma_stop, the mean strain of the
full run's Delta sigma_max, and the mean relative shortfall (1 - up-to-stop / full) of the samples where
they differ. Seeds: the job convention with entropy STOP_SEED, which no pinned constant of the suite uses.
(The engine's own stop is pinned bitwise to this derivation by tests/test_stops.py.)
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys

import numpy as np

STOP_SEED = 16_2026
POINTS = {
    (2, 64): (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4),
    (2, 128): (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4),
    (3, 16): (0.2, 0.25, 0.3, 0.35, 0.4, 0.45),
    (3, 24): (0.2, 0.25, 0.3, 0.35, 0.4, 0.45),
}


def one(args: tuple[int, int, float, int]) -> tuple[bool, float, float, float]:
    """(equal, gamma_stop, gamma of the full Delta sigma_max, relative shortfall) of one seed."""
    from hpcepm.job.tasks import make_task
    from hpcepm.model.engine import run
    from hpcepm.model.sample import SampleParams

    dim, L, R, s = args
    p = SampleParams(dim=dim, L=L, R=R, avalanches=True)
    r = run(p, make_task(p, STOP_SEED, s).seed)
    av = r.avalanches
    c = L ** (dim - 1)
    jumps = np.rint(av["dn"] * c).astype(np.int64)
    nmax = np.cumsum(jumps)  # n counts from the end of the preparation (dn_initial is not in it)
    hit = np.flatnonzero(np.maximum.accumulate(jumps) >= c - nmax)
    i = int(hit[0]) if hit.size else av.size - 1
    up_to = float(av["dsig"][: i + 1].max())
    g_stop = float(av["gamma"][i]) if hit.size else p.gamma_max
    return up_to == r.dsig_max, g_stop, r.gamma_at_dsig_max, 1.0 - up_to / r.dsig_max


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the table as JSON")
    a = ap.parse_args(argv)
    rows = []
    print(
        f"{'D':>2} {'L':>4} {'R':>5} {'n':>4} {'equal':>6} {'<g_stop>':>9} {'<g_dsig>':>9} {'shortfall':>9}"
    )
    with mp.get_context("fork").Pool(a.procs) as pool:
        for (dim, L), Rs in POINTS.items():
            for R in Rs:
                res = pool.map(one, [(dim, L, R, s) for s in range(a.samples)], chunksize=4)
                eq = np.array([x[0] for x in res])
                short = np.array([x[3] for x in res])[~eq]
                row = {
                    "D": dim,
                    "L": L,
                    "R": R,
                    "n": len(res),
                    "equal": float(eq.mean()),
                    "gamma_stop": float(np.mean([x[1] for x in res])),
                    "gamma_dsig": float(np.mean([x[2] for x in res])),
                    "shortfall": float(short.mean()) if short.size else 0.0,
                }
                rows.append(row)
                print(
                    f"{dim:>2} {L:>4} {R:>5.2f} {row['n']:>4} {row['equal']:>6.3f} {row['gamma_stop']:>9.3f} "
                    f"{row['gamma_dsig']:>9.3f} {row['shortfall']:>9.3f}",
                    flush=True,
                )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
