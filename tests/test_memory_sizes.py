"""hpcepm.model.memory's inventory as an upper bound of a real engine's memory (tracemalloc: numpy's
arrays and Python's objects), and the planner's float32 memory below float64's by what the arrays say."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hpcepm.model import memory as mm
from hpcepm.model.sample import SampleParams

REPO = Path(__file__).resolve().parents[1]

# A fresh process (no kernel or FFT plan of the shape cached by other tests): warm every code path on a
# tiny lattice first (numba's loads allocate Python objects), then measure the real one under tracemalloc.
_PROBE = r"""
import gc, json, os, sys, tempfile, tracemalloc
import numpy as np
from hpcepm.model.engine import Simulation, warm_up
from hpcepm.model.sample import SampleParams
from hpcepm.results import sidecar

dim, L, precision, S = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
aval = sys.argv[5] == "1"
if len(sys.argv) > 6:  # the lazy path's switch moved down, so that a small lattice runs it by default
    from hpcepm.model import paths
    paths.LAZY_MIN_L[dim] = int(sys.argv[6])
def params(L):
    return SampleParams(dim=dim, L=L, R=0.3, gamma_max=1.0, dgamma=0.01, precision=precision,
                        snapshots=tuple(0.1 * (i + 1) for i in range(S)), avalanches=aval)
out, key, d = {}, (dim, L, 0.3, float("nan"), 0), tempfile.mkdtemp()
def cycle(L):
    p = params(L)
    sim = Simulation(p, np.random.SeedSequence(5))
    mark("setup")
    sim.advance(0.5)
    mark("run")
    out["held"] = tracemalloc.get_traced_memory()[0]
    sidecar.save_checkpoint(os.path.join(d, "o.h5"), key, sim.save_state(), "h")
    mark("checkpoint")
    del sim
    gc.collect()
    state = sidecar.load_checkpoint(os.path.join(d, "o.h5"), key, "h")
    sim = Simulation.from_state(p, state)
    del state
    mark("resume")
    sim.advance()
    mark("run")
    sim.result()
    mark("result")
def mark(phase):
    out[phase] = max(out.get(phase, 0), tracemalloc.get_traced_memory()[1])
    tracemalloc.reset_peak()
warm_up()
tracemalloc.start()
cycle(4)
tracemalloc.stop()
out.clear()
gc.collect()
tracemalloc.start()
cycle(L)
print(json.dumps(out))
"""


def _measure(*args) -> dict:
    r = subprocess.run([sys.executable, "-c", _PROBE, *map(str, args)], cwd=REPO, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("dim,L,precision,S,aval,lazy_min", [
    (2, 256, "float64", 0, False, None), (2, 256, "float32", 2, True, None),
    (3, 24, "float64", 1, False, None), (3, 48, "float64", 1, False, None),
    (2, 256, "float64", 0, False, 256),
])
def test_memory_estimate_bounds_a_real_engine(dim, L, precision, S, aval, lazy_min, monkeypatch):
    """tracemalloc of a real engine (a run, a checkpoint written, the task resumed from it, its result):
    held after the run <= the declared held arrays, every phase's peak <= held + the largest transient
    (model.memory.worker_bytes), and the bound within 1.6 x of the measured peak. Without avalanche
    records (whose list is declared at its end-of-run bound), the declared arrays without the fixed
    allowance for small objects (SMALL_BYTES) are the measured held within 6 % + 64 KiB: an array the
    inventory forgets shows there, where the 1 MiB allowance would hide it in the bounds (measured
    68.3 / 68.7 B per site at 2D L = 256, 459 / 438 at 3D L = 24). The lazy path (3D L = 48 by default,
    2D L = 256 with its switch moved down in both processes): its arrays are listed, and without the
    event arrays' room to grow (lazy_events: not used by these runs) within 1.5 % + 64 KiB (measured
    111.1 B per site held against 111.8 listed at 3D L = 48, 104.4 / 104.5 at 2D L = 256; the peak the
    resume, where the lazy path's tables are built on the loaded state)."""
    from hpcepm.model import paths

    extra = ()
    if lazy_min is not None:
        monkeypatch.setitem(paths.LAZY_MIN_L, dim, lazy_min)
        extra = (lazy_min,)
    lazy = paths.chooses_lazy(dim, L, precision)
    p = SampleParams(dim=dim, L=L, R=0.3, gamma_max=1.0, dgamma=0.01, precision=precision,
                     snapshots=tuple(0.1 * (i + 1) for i in range(S)), avalanches=aval)
    arrays = mm.worker_arrays(p)
    assert any(a.part == "lazy" for a in arrays) == lazy == (lazy_min is not None or L == 48)
    m = _measure(dim, L, precision, S, int(aval), *extra)
    peak = max(m[k] for k in ("setup", "run", "checkpoint", "resume", "result"))
    assert m["held"] <= mm.held_bytes(arrays), (m, mm.held_bytes(arrays))
    if not aval:
        listed = mm.held_bytes(arrays) - mm.SMALL_BYTES
        tol = 0.06
        if lazy:
            _, cap0, cap = mm.lazy_events(dim, L)
            listed -= 40 * (cap - cap0)
            tol = 0.015
        assert abs(listed - m["held"]) <= tol * m["held"] + 64 * 1024, (listed, m["held"])
    assert peak <= mm.worker_bytes(p) <= 1.6 * peak, (m, mm.worker_bytes(p))


def test_memory_float32_plan_below_float64_by_the_arrays(tmp_path):
    """`--plan --json` of the same job in float64 and float32 (2D L = 512, 2 snapshots): the memory per
    worker differs by what the arrays say: s, th 8 N; g and Ghat 8 N + 8 N_h against float32's own rows
    4 N; the FFT buffers 4 (N + 3 N_h); and in the largest transient (the resume, in both) the state's
    s, th 8 N (its largest array, the snapshot counts, is 8 N in both)."""
    body = """
name: p
seed: 1
gamma_max: 1.0
precision: {prec}
snapshots: [0.2, 0.4]
ensembles:
  - dim: 2
    L: [512]
    R: [0.3]
    samples: 2
"""
    got = {}
    for prec in ("float64", "float32"):
        path = tmp_path / f"{prec}.yaml"
        path.write_text(body.format(prec=prec))
        r = subprocess.run([sys.executable, "-m", "hpcepm.cli.campaign", str(path), "--plan", "--json"],
                           cwd=REPO, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        got[prec] = json.loads(r.stdout)["rows"][0]["memory_per_worker_bytes"]
    N, n_half = 512**2, 512 * 257
    held = 2 * 4 * N + (8 * N + 8 * n_half - 4 * N) + 4 * (N + 3 * n_half)
    resume = 2 * 4 * N  # the state's s, th; the largest array is the snapshot counts (8 N) in both
    assert got["float64"] - got["float32"] == held + resume, got
