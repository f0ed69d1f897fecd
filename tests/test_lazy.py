"""The lazy path (hpcepm.model.lazy, lazyfield, paths): the eager path's dynamics, its certificate
checked against an eager copy on every step (debug mode), resume, threads, the path's choice and identity."""

from __future__ import annotations

import numpy as np
import pytest

from hpcepm.model import paths
from hpcepm.model.engine import Simulation, choose_path
from hpcepm.model.kernel import make_kernel
from hpcepm.model.lazy import bound_tables, geometry, near_tables
from hpcepm.model.lazyfield import LazyBoundViolation
from hpcepm.model.sample import SampleParams

# (dim, L, block): 4 .. 8 blocks per axis, so that most blocks are deferred at most steps
SHAPES = [(2, 32, 4), (2, 64, 8), (3, 16, 4)]
VARIANTS = [("standard", 0.22, None), ("force_balanced", 0.25, None), ("random_thresholds", 0.45, 0.3),
            ("force_balanced_copula", 0.25, None)]


def params(dim, L, variant="standard", R=0.22, M=None, **kw) -> SampleParams:
    base = {"dim": dim, "L": L, "R": R, "variant": variant, "M": M, "stop": "gamma_max", "gamma_max": 1.0}
    base.update(kw)
    return SampleParams(**base)


def pair(p: SampleParams, seed: int, **lazy_options):
    """(eager result, lazy result, the lazy Simulation), the lazy one in debug mode unless told."""
    eager = Simulation(p, seed, path="eager")
    eager.advance()
    opts = {"debug": True} | lazy_options
    lazy = Simulation(p, seed, path="lazy", lazy_options=opts)
    lazy.advance()
    return eager.result(), lazy.result(), lazy


def assert_same_dynamics(a, b) -> None:
    """The eager path's dynamics: counters and Delta n_max exactly, strains and curves to round-off."""
    assert a.counters == b.counters
    assert a.dn_max == b.dn_max and a.dn_initial == b.dn_initial
    assert abs(a.gamma_at_dn_max - b.gamma_at_dn_max) < 1e-12
    assert abs(a.dsig_max - b.dsig_max) < 1e-12
    np.testing.assert_array_equal(np.isnan(a.sigma), np.isnan(b.sigma))
    np.testing.assert_allclose(a.sigma, b.sigma, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.n, b.n)
    assert a.gamma_stop == pytest.approx(b.gamma_stop, abs=1e-12)


@pytest.mark.parametrize("dim, L, block", SHAPES)
@pytest.mark.parametrize("variant, R, M", VARIANTS)
def test_lazy_path_has_the_eager_dynamics(dim, L, block, variant, R, M):
    """Same triggers, unstable sets (debug mode checks every step against an eager copy), counters,
    Delta n_max; seeds 101, 102, both stop rules (the constants here are tolerances, not measured values)."""
    for seed, stop in ((101, "gamma_max"), (102, "dn_final")):
        p = params(dim, L, variant, R, M, stop=stop, gamma_max=2.0 if stop == "dn_final" else 1.0)
        a, b, sim = pair(p, seed, block=block)
        assert_same_dynamics(a, b)
        assert a.counters["triggers"] > (10 if stop == "gamma_max" else 0)
        st = sim.lazy.stats
        assert st["steps"] == a.counters["steps"]
        # the point of the path: most steps sync a small part of the lattice
        assert st["synced"] < 0.5 * st["steps"] * (L ** dim // block)
        assert b.residual_mean_stress < 1e-12 and b.residual_line_means < 1e-12


def test_lazy_path_without_flushes_is_bitwise_the_sparse_eager_path():
    """A sync adds each pending event with the eager sparse add, in event order: with no flush (period
    and flush cost out of reach) every trigger strain, Delta n_max and the field are bitwise those of
    the eager path run on sparse steps only (switch = N)."""
    p = params(2, 32)
    eager = Simulation(p, 5, path="eager", switch=p.N)
    lazy = Simulation(p, 5, path="lazy", switch=p.N, lazy_options={"block": 4, "period": 10**9})
    old = paths.FLUSH_COST
    paths.FLUSH_COST = 1e12
    try:
        eager.advance()
        lazy.advance()
    finally:
        paths.FLUSH_COST = old
    assert lazy.lazy.stats["flushes"] == 0
    a, b = eager.result(), lazy.result()  # lazy.result() syncs every site exactly (its final flush)
    assert a.counters == b.counters and a.counters["fft_steps"] == 0
    assert a.gamma_at_dn_max == b.gamma_at_dn_max and a.dn_max == b.dn_max and a.dsig_max == b.dsig_max
    # the last flush is an FFT of every event since the start: compare the field before it, synced
    # segment by segment instead (the eager add), which is the sparse path's field bit for bit
    lazy2 = Simulation(p, 5, path="lazy", lazy_options={"block": 4, "period": 10**9})
    paths.FLUSH_COST = 1e12
    try:
        lazy2.advance()
    finally:
        paths.FLUSH_COST = old
    lazy2.lazy.sync_all(lazy2.th, lazy2._gload)
    assert lazy2.s.tobytes() == eager.s.tobytes()


def test_bound_tables_contain_the_kernel_over_each_block():
    """Far field: G(j - x) in [TC - TW, TC + TW] for every site j of every block beyond the 3 x 3 blocks
    around the source's, the interval no wider than the window's range; near field: the same per
    segment (one row of B sites) of those 9 blocks, the source site itself left out (a step syncs its
    sources' segments), and TC = TW = 0 on the near blocks. 2D L = 24, B = 4."""
    dim, L, B = 2, 24, 4
    m = L // B
    geo = geometry(dim, L, B)
    g = make_kernel(dim, L).g
    tc, tw = bound_tables(g, geo)
    nc, nw = near_tables(g, geo)
    NB = m * m
    rng = np.random.default_rng(3)
    near_checked = 0
    for x in rng.choice(L * L, size=12, replace=False):
        x1, x2 = divmod(int(x), L)
        ph = (x1 % B) * B + (x2 % B)
        for q1 in range(m):
            for q2 in range(m):
                d1, d2 = (q1 - x1 // B) % m, (q2 - x2 // B) % m
                c, w = float(tc[ph * NB + d1 * m + d2]), float(tw[ph * NB + d1 * m + d2])  # float32 tables
                rows = (np.arange(q1 * B, q1 * B + B) - x1) % L
                win = g[np.ix_(rows, (np.arange(q2 * B, q2 * B + B) - x2) % L)]
                if d1 in (0, 1, m - 1) and d2 in (0, 1, m - 1):
                    assert c == 0.0 and w == 0.0
                    s1, s2 = (d1 + 1) % m - 1, (d2 + 1) % m - 1  # -1, 0, 1
                    for a in range(B):
                        row = win[a].copy()
                        if s1 == 0 and s2 == 0 and a == x1 % B:
                            assert row[x2 % B] == -1.0
                            row = np.delete(row, x2 % B)
                        i = ph * 27 * B + (9 + (s1 + 1) * 3 + s2 + 1) * B + a
                        cn, wn = float(nc[i]), float(nw[i])
                        assert row.max() <= cn + wn and row.min() >= cn - wn
                        assert wn <= 0.5 * (row.max() - row.min()) * (1 + 1e-6) + 1e-7 * abs(cn) + 1e-300
                        near_checked += 1
                    continue
                assert win.max() <= c + w and win.min() >= c - w
                assert w <= 0.5 * (win.max() - win.min()) * (1 + 1e-6) + 1e-7 * abs(c)
    assert near_checked == 12 * 9 * B


def test_halved_bound_is_caught():
    """A planted bug, the half-ranges halved: the debug mode must find a deferred site outside them."""
    p = params(2, 32)
    sim = Simulation(p, 101, path="lazy", lazy_options={"block": 4, "debug": True, "bound_scale": 0.5})
    with pytest.raises(LazyBoundViolation):
        sim.advance()


def test_site_near_threshold_far_from_the_avalanche():
    """A site 1e-12 below its threshold far from everything: never missed (the debug mode checks every
    step), it is the first trigger, and the dynamics stay the eager path's."""
    dim, L = 2, 32
    rng = np.random.default_rng(11)
    sigma = rng.uniform(-0.5, 0.5, (L, L))
    th = np.ones((L, L))
    sigma[3, 3] = 0.9  # the first trigger
    sigma[20, 25] = 1.0 - 1e-12  # far from it, within 1e-12 of its threshold
    p = params(dim, L, gamma_max=0.5)
    eager = Simulation(p, 3, state=(sigma, th), path="eager")
    lazy = Simulation(p, 3, state=(sigma, th), path="lazy", lazy_options={"block": 4, "debug": True})
    eager.advance()
    lazy.advance()
    assert_same_dynamics(eager.result(), lazy.result())


@pytest.mark.parametrize("dim, L, block", [(2, 32, 4), (3, 16, 4)])
def test_lazy_resume_is_bitwise(dim, L, block):
    """save_state at a partial strain (pending events, deferred segments), from_state, continue: bitwise
    the uninterrupted lazy run."""
    p = params(dim, L)
    full = Simulation(p, 9, path="lazy", lazy_options={"block": block})
    full.advance()
    part = Simulation(p, 9, path="lazy", lazy_options={"block": block})
    part.advance(0.45)
    st = part.save_state()
    assert int(st["lazy_E"]) > int(st["lazy_Ef"])  # a state with pending events
    resumed = Simulation.from_state(p, st)
    assert resumed.path == "lazy" and resumed.lazy.B == block
    resumed.advance()
    a, b = full.result(), resumed.result()
    assert a.counters == b.counters
    for x, y in ((a.sigma, b.sigma), (a.n, b.n), (full.s, resumed.s)):
        assert x.tobytes() == y.tobytes()
    assert a.gamma_at_dn_max == b.gamma_at_dn_max


def test_lazy_threads_are_bitwise_the_same():
    p1 = params(2, 64)
    p2 = params(2, 64, threads=2)
    runs = []
    for p in (p1, p2):
        sim = Simulation(p, 4, path="lazy", lazy_options={"block": 8})
        sim.advance()
        runs.append((sim.result(), sim.s.copy()))
    (a, sa), (b, sb) = runs
    assert a.sigma.tobytes() == b.sigma.tobytes() and sa.tobytes() == sb.tobytes()
    assert a.counters == b.counters


def test_path_choice_by_size_and_refusals():
    assert choose_path(params(2, 256)) == "eager"
    assert choose_path(params(2, paths.LAZY_MIN_L[2])) == "lazy"
    assert choose_path(params(3, paths.LAZY_MIN_L[3])) == "lazy"
    assert choose_path(params(3, paths.LAZY_MIN_L[3], precision="float32")) == "eager"
    with pytest.raises(ValueError, match="float64 only"):
        choose_path(params(2, 64, precision="float32"), "lazy")
    with pytest.raises(ValueError, match="path must be"):
        choose_path(params(2, 64), "fast")
    with pytest.raises(ValueError, match="multiple of the block side"):
        Simulation(params(2, 36), 1, path="lazy")


def test_lazy_state_refuses_a_wrong_entry():
    p = params(2, 32, gamma_max=0.5)
    sim = Simulation(p, 9, path="lazy", lazy_options={"block": 4})
    sim.advance(0.2)
    st = sim.save_state()
    st["lazy_S"] = st["lazy_S"][:-1]
    with pytest.raises(ValueError, match="lazy_S"):
        Simulation.from_state(p, st)


def test_benchmark_quick_pairs_have_the_same_dynamics(tmp_path):
    """benchmarks/lazy_engine.py --quick: every eager / lazy pair has the same counters and Delta n_max,
    and --report renders the README's table of them."""
    import json

    from benchmarks import lazy_engine

    out = tmp_path / "q.json"
    assert lazy_engine.main(["--quick", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 2 and all(r["same"] for r in rows)
    assert all(r["counters"]["triggers"] > 0 for r in rows)
    assert all(r["lazy_stats"]["steps"] == r["counters"]["steps"] for r in rows)
    table = lazy_engine.report(rows).splitlines()
    assert len(table) == 4 and table[2].startswith("| 2 | 128 |") and "| yes |" in table[2]
