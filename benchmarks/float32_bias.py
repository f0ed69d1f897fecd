"""The bias of float32's stress adds at large L: the mean stress change of one-site events, emulated.

    python -m benchmarks.float32_bias [--events 20] [--json out.json]

The engine stores s = sigma - gamma in the working precision and adds d G(. - i) for each yielding site i
(hpcepm.model.propagator). The mean of that add is exactly d sum_r G(r) / N = -d / N (kernel convention
sum G = -1). In float32 every site rounds its add to its own spacing (~1.2e-7 for |s| in [1, 2)); where
the far field |G(r)| and the uniform part 1/N fall near or below half that spacing, the rounding is no
longer random: a constant add below half the spacing is dropped at every site, one just above it is
doubled. Per (D, L, gamma), a float32 field s = sigma - gamma with sigma ~ Normal(0.3, 0.3) (a loaded
state, seeded), then `--events` one-site adds with d = 1 at random sites, each as the engine does it
(float32 d times the float32 kernel row, added in float32); the measured mean change of s, summed in
float64, against the exact -events / N:

    bias = (mean change measured - exact) / |exact|

Prints the table; float64's bias is ~1e-13 at every size (shown for one L per D as the control).

    python -m benchmarks.float32_bias --engine     the same with the engine's own adds

`--engine` applies the events through hpcepm.model.propagator.Propagator in float32, as a run does:
`--events` sparse steps of one site and of 8 sites (the kernel table and layout of that size), then one
FFT step of k_star + 1 sites, each with d ~ Exp(1) at random sites, on the same kind of loaded field, and
reports the bias of each path against the exact -sum(d) / N.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

SHAPES = {2: (256, 512, 1024, 2048, 4096), 3: (32, 64, 96, 128, 164)}
GAMMAS = (0.0, 0.5, 1.5)


def bias(dim: int, L: int, gamma: float, events: int, dtype: type, seed: int = 17) -> float:
    """The relative bias of the module docstring for one (D, L, gamma) and dtype."""
    from hpcepm.model.kernel import build_kernel

    g = build_kernel(dim, L).g.astype(dtype)
    rng = np.random.default_rng(seed)
    N = L**dim
    s = (rng.normal(0.3, 0.3, size=(L,) * dim) - gamma).astype(dtype)
    before = float(np.sum(s, dtype=np.float64))
    for _ in range(events):
        shift = tuple(int(v) for v in rng.integers(0, L, size=dim))
        s += dtype(1.0) * np.roll(g, shift, axis=tuple(range(dim)))
    measured = (float(np.sum(s, dtype=np.float64)) - before) / N
    exact = -events / N
    return (measured - exact) / abs(exact)


def engine_bias(dim: int, L: int, gamma: float, events: int, seed: int = 17) -> dict[str, float]:
    """{path: bias} of the engine's float32 adds (module docstring, --engine)."""
    from hpcepm.model.propagator import Propagator

    prop = Propagator((dim, L), precision="float32")
    rng = np.random.default_rng(seed)
    N = L**dim
    s0 = (rng.normal(0.3, 0.3, size=N) - gamma).astype(np.float32)
    out = {}
    for name, k, reps in (("sparse k=1", 1, events), ("sparse k=8", 8, max(1, events // 8)),
                          ("fft", prop.k_star + 1, 1)):
        s = s0.copy()
        dsum = 0.0
        for _ in range(reps):
            sites = rng.choice(N, size=k, replace=False).astype(np.int64)
            d = rng.exponential(1.0, size=k)
            (prop.apply_fft if name == "fft" else prop.apply_sparse)(s, sites, d, k)
            dsum += float(d.sum())
        measured = (float(np.sum(s, dtype=np.float64)) - float(np.sum(s0, dtype=np.float64))) / N
        out[name] = (measured + dsum / N) / (dsum / N)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=20)
    ap.add_argument("--json", default=None)
    ap.add_argument("--engine", action="store_true", help="the engine's own adds (Propagator, float32)")
    a = ap.parse_args(argv)
    rows = []
    if a.engine:
        print(f"{'D':>2} {'L':>5} {'gamma':>5} {'sparse k=1':>11} {'sparse k=8':>11} {'fft':>11}")
        for dim, Ls in SHAPES.items():
            for L in Ls:
                for gamma in GAMMAS:
                    b = engine_bias(dim, L, gamma, a.events)
                    rows.append({"D": dim, "L": L, "gamma": gamma, **b})
                    print(f"{dim:>2} {L:>5} {gamma:>5.2f} " + " ".join(f"{v:>11.3e}" for v in b.values()),
                          flush=True)
    else:
        print(f"{'D':>2} {'L':>5} {'gamma':>5} {'float32 bias':>13} {'float64 bias':>13}")
        for dim, Ls in SHAPES.items():
            for L in Ls:
                for gamma in GAMMAS:
                    b32 = bias(dim, L, gamma, a.events, np.float32)
                    b64 = bias(dim, L, gamma, a.events, np.float64) if L == Ls[0] else float("nan")
                    rows.append({"D": dim, "L": L, "gamma": gamma, "float32": b32, "float64": b64})
                    print(f"{dim:>2} {L:>5} {gamma:>5.2f} {b32:>13.3e} {b64:>13.3e}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
