"""The end of the preparation (hpcepm/model/observables.py, "n from loading"): the relaxation of an unstable
start at gamma = 0 is recorded apart and its yields are not in n, so n(gamma), its jumps, Delta n_max, the
snapshots and the dn_final stop count the yields of AQS steps only; a stable start is unchanged bitwise."""

from __future__ import annotations

import numpy as np
import pytest
from result_digest import result_digest

from hpcepm.model import stops
from hpcepm.model.engine import Simulation
from hpcepm.model.reference import ReferenceSimulation
from hpcepm.model.sample import SampleParams


def _fill(ever: np.ndarray) -> int:
    """Max over axes and lines of the number of the line's sites in `ever` (an (L,)*D bool array)."""
    dim = ever.ndim
    return max(int(ever.sum(axis=tuple(b for b in range(dim) if b != a)).max()) for a in range(dim))


def _logged(p: SampleParams, seed: int) -> tuple[Simulation, list[tuple[int, np.ndarray]]]:
    """A finished run (every step in Python) with the log of each step's yielding sites and avalanche id."""
    sim = Simulation(p, seed)
    sim.fast = False  # every yield goes through Recorder.yields (the numba loop gives the same bits)
    log: list[tuple[int, np.ndarray]] = []
    inner = sim.rec.yields

    def yields(sites: np.ndarray, k: int) -> int:
        log.append((sim.rec.aval_id, sites[:k].copy()))
        return inner(sites, k)

    sim.rec.yields = yields
    sim.advance()
    return sim, log


RT = dict(dim=2, L=32, R=0.45, variant="random_thresholds", M=0.7, gamma_max=2.0, dgamma=0.01,
          avalanches=True, snapshots=(0.0, 0.3, 1.0))


@pytest.mark.parametrize("seed", [1, 2])
def test_n_from_loading(seed):
    """n(gamma) = line fill of the sites yielded in AQS steps only: 0 before the first trigger, and
    Delta n_max is the largest jump of that fill over the avalanches of the loading, derived here from the
    yield log; under the former counting (the preparation's marks kept) it differs for these seeds."""
    p = SampleParams(**RT)
    sim, log = _logged(p, seed)
    r = sim.result()
    shape, c = (p.L,) * p.dim, p.L ** (p.dim - 1)
    ids = sorted({a for a, _ in log})
    assert r.dn_initial > 0 and len(ids) == r.avalanches.size + 1  # id 1: the relaxation, then the AQS steps
    prep = np.zeros(p.N, dtype=bool)
    for a, sites in log:
        if a == ids[0]:
            prep[sites] = True
    assert _fill(prep.reshape(shape)) == round(r.dn_initial * c)  # dn_initial: the preparation's n alone
    assert r.n[0] == 0.0 and r.n[p.grid < r.avalanches["gamma"][0]].max() == 0.0
    for keep_prep in (False, True):  # the rule, and the former counting
        ever = prep.copy() if keep_prep else np.zeros(p.N, dtype=bool)
        before, jumps = _fill(ever.reshape(shape)), []
        for a in ids[1:]:
            for b, sites in log:
                if b == a:
                    ever[sites] = True
            after = _fill(ever.reshape(shape))
            jumps.append(after - before)
            before = after
        jumps = np.array(jumps)
        if keep_prep:
            assert jumps.max() / c != r.dn_max  # the test tells the two countings apart
            continue
        np.testing.assert_array_equal(r.avalanches["dn"], jumps / c)
        i = int(np.argmax(jumps))  # the first largest
        assert r.dn_max == jumps[i] / c and r.gamma_at_dn_max == r.avalanches["gamma"][i]
        assert r.n[-1] == np.cumsum(jumps)[-1] / c
    # snapshots count from the end of the preparation too: at gamma = 0 nothing, and n is their line fill
    assert not r.snapshot_counts[0].any()
    for snap, g in zip(r.snapshot_counts, p.snapshots, strict=True):
        assert _fill(snap > 0) / c == r.n[int(round(g / p.dgamma))]


def test_n_from_loading_engine_and_reference():
    """The reference implementation resets the marks alike: same n(gamma), jumps and Delta n_max bitwise."""
    p = SampleParams(dim=2, L=12, R=0.45, variant="random_thresholds", M=0.75, gamma_max=0.6, dgamma=0.02,
                     avalanches=True, snapshots=(0.0, 0.3))
    e = Simulation(p, 3)
    e.advance()
    a = e.result()
    ref = ReferenceSimulation(p, 3)
    ref.advance()
    b = ref.result()
    assert a.dn_initial == b.dn_initial > 0 and a.n[0] == b.n[0] == 0.0
    np.testing.assert_array_equal(a.n, b.n)
    np.testing.assert_array_equal(a.avalanches["dn"], b.avalanches["dn"])
    np.testing.assert_array_equal(a.snapshot_counts, b.snapshot_counts)
    assert a.dn_max == b.dn_max and a.n[-1] > 0


def test_n_from_loading_survives_a_restart():
    """A state saved after the preparation holds the reset marks: the continuation is bitwise the same."""
    p = SampleParams(**RT)
    whole = Simulation(p, 1)
    whole.advance()
    part = Simulation(p, 1)
    part.advance(0.0)  # the preparation, and no AQS step yet
    assert part.rec.nmax == 0 and not part.rec.counts.any() and part.rec.dn_initial > 0
    back = Simulation.from_state(p, part.save_state())
    back.advance()
    a, b = whole.result(), back.result()
    for f in ("n", "sigma", "avalanches", "snapshot_counts"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert (a.dn_max, a.gamma_at_dn_max, a.dn_initial) == (b.dn_max, b.gamma_at_dn_max, b.dn_initial)


def test_dn_final_stop_exact_under_the_new_counting():
    """The dn_final stop of random_thresholds comes at the first step with jmax >= c - nmax, nmax the sum of
    the loading's jumps only (the preparation not in it), and Delta n_max is bitwise the full run's."""
    p_full = SampleParams(**{**RT, "snapshots": ()})
    p_stop = SampleParams(**{**RT, "snapshots": (), "avalanches": False, "stop": "dn_final"})
    c = p_full.L ** (p_full.dim - 1)
    moved = 0
    for seed in (1, 2, 3):
        full = Simulation(p_full, seed)
        full.advance()
        f = full.result()
        s = Simulation(p_stop, seed)
        s.advance()
        st = s.result()
        jumps = np.rint(f.avalanches["dn"] * c).astype(np.int64)
        jmax = np.maximum.accumulate(jumps)
        i = int(np.flatnonzero(jmax >= c - np.cumsum(jumps))[0])
        assert st.gamma_stop == f.avalanches["gamma"][i] and st.counters["triggers"] == i + 1
        assert st.dn_max == f.dn_max and st.gamma_at_dn_max == f.gamma_at_dn_max
        assert stops.answer_final(s.rec.jmax, s.rec.nmax, c) and s.rec.nmax == np.cumsum(jumps)[i]
        # with the preparation counted in n the rule would have held earlier in some of these seeds
        prep = round(f.dn_initial * c)
        moved += int(np.flatnonzero(jmax >= c - prep - np.cumsum(jumps))[0]) < i
    assert moved > 0




# Measured with the code before the preparation's marks were reset (commit 5f8bb0b), sparse path (no FFT:
# numpy and numba arithmetic only). A stable start has no relaxation, so the rule changes nothing there
# (force_balanced_copula is the former force_balanced start, bitwise).
STABLE_START_DIGESTS = {
    "standard": "d402810507f7cdef760307dfd4213646f6bddb95e4590ceb48a2fd3869a0a2b5",
    "force_balanced_copula": "d7c0eaa4313d7dab27ae1e4da5cd2fdf58cb17a7382d3e6c004c53814edc3973",
}


@pytest.mark.parametrize("variant", sorted(STABLE_START_DIGESTS))
def test_stable_start_unchanged_bitwise(variant):
    p = SampleParams(dim=2, L=24, R=0.3, variant=variant, gamma_max=1.5, dgamma=0.01, avalanches=True,
                     snapshots=(0.0, 0.5, 1.5))
    sim = Simulation(p, 5, switch=p.N)
    sim.advance()
    r = sim.result()
    assert r.dn_initial == 0.0 and r.counters["fft_steps"] == 0
    assert result_digest(r) == STABLE_START_DIGESTS[variant]
