"""hpcepm.model.reference against the engine: same seed, same trajectory."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hpcepm.model.kernel import make_kernel
from hpcepm.model.reference import (
    ReferenceSimulation,
    draw_new_thresholds,
    invariant_line_means,
    line_fill,
    reference_run,
    task_streams,
)
from hpcepm.model.sample import SampleParams


def _roll_kernel(g: np.ndarray, flat: int) -> np.ndarray:
    """G(r - r_j): the real-space kernel centred on site j (plain np.roll, for checking only)."""
    return np.roll(g, np.unravel_index(flat, g.shape), axis=tuple(range(g.ndim)))


# ---- reference conventions -------------------------------------------------------------------------


def test_task_streams_spawn_key_convention():
    ss = np.random.SeedSequence(1234, spawn_key=(0, 2, 32, 300000000, 5))
    gens = task_streams(ss)
    for k, g in enumerate(gens):
        child = np.random.SeedSequence(1234, spawn_key=ss.spawn_key + (k,))
        want = np.random.Generator(np.random.PCG64(child))
        assert np.array_equal(g.random(8), want.random(8))
    # an int seed is SeedSequence(int)
    a, b = task_streams(7)[1], task_streams(np.random.SeedSequence(7))[1]
    assert np.array_equal(a.random(4), b.random(4))


@pytest.mark.parametrize("bad", [-1, 1.5, "3", True, None])
def test_invalid_seed_raises_naming_seed(bad):
    with pytest.raises(ValueError, match="seed"):
        task_streams(bad)


def test_invalid_state_raises_naming_it():
    p = SampleParams(2, 8, 0.3)
    with pytest.raises(ValueError, match="sigma"):
        ReferenceSimulation(p, 1, state=(np.zeros((8, 9)), np.ones((8, 8))))
    with pytest.raises(ValueError, match="thresholds"):
        ReferenceSimulation(p, 1, state=(np.zeros((8, 8)), -np.ones((8, 8))))
    with pytest.raises(ValueError, match="params"):
        ReferenceSimulation({"dim": 2}, 1)


@pytest.mark.parametrize("dim,L", [(2, 8), (3, 6), (2, 7)])
def test_fft_step_equals_sum_of_shifted_kernels(dim, L):
    p = SampleParams(dim, L, 0.3)
    shape = (L,) * dim
    sim = ReferenceSimulation(p, 0, state=(np.zeros(shape), np.ones(shape)))
    sites, d = np.array([0, 5, L**dim - 1]), np.array([0.7, -0.2, 1.3])
    sim._apply(sites, d)
    g = make_kernel(dim, L).g
    want = sum(dj * _roll_kernel(g, j) for j, dj in zip(sites, d, strict=True))
    np.testing.assert_allclose(sim.sigma, want, rtol=0, atol=1e-14)


def test_eta_order_increasing_flat_index_and_increment_formula():
    """Initial relaxation: U = {j: |sigma_j| > th_j} in flat order takes eta_0, eta_1, ... and
    d_j = sign(sigma_j)(|sigma_j| - th_j + eta_j); then sigma <- sigma + G * d."""
    L = 8
    sigma = np.zeros((L, L))
    sigma[1, 2], sigma[5, 0] = 1.5, -1.2  # flat 10 < 40
    p = SampleParams(2, L, 0.3, gamma_max=0.0, avalanches=True)
    seed = np.random.SeedSequence(6)
    eta = task_streams(seed)[1].standard_exponential(2)
    assert eta.min() > 0.35  # the seed keeps both sites stable after one step (so one step only)
    sim = ReferenceSimulation(p, seed, state=(sigma.copy(), np.ones((L, L))))
    sim.advance()
    d = np.array([1.5 - 1.0 + eta[0], -(1.2 - 1.0 + eta[1])])
    g = make_kernel(2, L).g
    want = sigma + d[0] * _roll_kernel(g, 10) + d[1] * _roll_kernel(g, 40)
    np.testing.assert_allclose(sim.sigma, want, rtol=0, atol=1e-14)
    r = sim.result()
    assert r.counters == {"triggers": 0, "steps": 1, "events": 2, "fft_steps": 1, "sparse_steps": 0,
                          "sparse_events": 0}
    # The relaxation of the unstable start is no AQS step: recorded apart, not in the maxima or the list.
    assert r.dsig_initial == pytest.approx(d.sum() / L**2, abs=1e-15) and r.dn_initial == 1 / L
    assert math.isnan(r.dsig_max) and math.isnan(r.dn_max) and r.avalanches.size == 0


def test_trigger_yields_at_one_minus_eps_with_d_equal_eta():
    """The argmin site yields by eta even when rounding leaves it a hair below threshold."""
    L = 8
    sigma = np.full((L, L), -0.5)
    sigma[3, 3] = 1.0 - 1e-16
    p = SampleParams(2, L, 0.3, gamma_max=0.01, dgamma=0.01)
    seed = 11
    eta0 = task_streams(seed)[1].standard_exponential()
    sim = ReferenceSimulation(p, seed, state=(sigma, np.ones((L, L))))
    sim.advance()
    assert sim.counters["triggers"] >= 1
    assert sim._counts[3, 3] >= 1
    # the first trigger's increment is eta_0: its stress drop is eta_0 / N
    first = ReferenceSimulation(p, seed, state=(sigma, np.ones((L, L))))
    first.advance(gamma=1e-15)
    assert first.counters["triggers"] == 1 and first.counters["events"] == 1
    assert first.dsig_max == pytest.approx(eta0 / L**2, rel=1e-14)
    assert first.sigma[3, 3] == pytest.approx(1.0 - eta0, abs=1e-14)


def test_new_thresholds_skip_nonpositive_draws_keeping_stream_order():
    class FakeRng:
        def __init__(self, zs):
            self.zs = list(zs)

        def standard_normal(self, k):
            out, self.zs = self.zs[:k], self.zs[k:]
            return np.array(out)

    th = draw_new_thresholds(FakeRng([0.5, -10.0, 1.0, -20.0, 2.0, 3.0]), 3)
    np.testing.assert_array_equal(th, [1.05, 1.1, 1.2])  # z = -10 gives th = 0 (skipped), -20 too


def test_line_fill_is_max_fraction_over_line_families():
    e2 = np.zeros((4, 4), dtype=bool)
    e2[:3, 1] = True  # 3 of the 4 sites of column y=1
    assert line_fill(e2) == 0.75
    e3 = np.zeros((4, 4, 4), dtype=bool)
    e3[:, :, 2] = True  # the whole z-plane 2 (z-planes count for n in 3D)
    e3[0, 0, 0] = True
    assert line_fill(e3) == 1.0
    e3[:, :, 2] = False
    e3[1, :2, :] = True  # 8 of 16 in x-plane 1
    assert line_fill(e3) == 0.5


def test_invariant_line_means_are_rows_then_columns():
    a = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(invariant_line_means(a), np.r_[a.mean(axis=1), a.mean(axis=0)])


# ---- reference runs --------------------------------------------------------------------------------

CASES = [
    SampleParams(2, 16, 0.3, gamma_max=0.6, dgamma=0.02),
    SampleParams(2, 15, 0.6, gamma_max=0.6, dgamma=0.02),
    SampleParams(3, 8, 0.3, gamma_max=0.6, dgamma=0.02),
    SampleParams(2, 16, 0.3, variant="force_balanced", gamma_max=0.6, dgamma=0.02),
    SampleParams(3, 6, 0.6, variant="force_balanced", gamma_max=0.6, dgamma=0.02),
    SampleParams(2, 16, 0.45, variant="random_thresholds", M=1.2, gamma_max=0.6, dgamma=0.02),
    SampleParams(3, 6, 0.45, variant="random_thresholds", M=0.8, gamma_max=0.6, dgamma=0.02),
    SampleParams(2, 4, 0.6, gamma_max=0.6, dgamma=0.02),
    SampleParams(3, 5, 2.0, gamma_max=0.6, dgamma=0.02),
    SampleParams(2, 16, 1e-3, gamma_max=1.2, dgamma=0.02),  # one system-spanning avalanche
]


def _ids(p: SampleParams) -> str:
    return f"{p.variant}-D{p.dim}-L{p.L}-R{p.R}"


@pytest.mark.parametrize("p", CASES, ids=_ids)
def test_reference_invariants_and_stability(p):
    sim = ReferenceSimulation(p, 5)
    for g in np.linspace(0.0, p.gamma_max, 7):
        sim.advance(g)
        assert np.all(np.abs(sim.sigma) <= sim.thresholds)  # every avalanche ends stable
    assert sim.done
    r = sim.result()
    assert r.residual_mean_stress < 1e-12
    assert r.residual_line_means < 1e-12
    c = r.counters
    assert c["triggers"] > 0 and c["events"] >= c["steps"] >= c["triggers"]
    assert np.all(np.isfinite(r.sigma)) and np.all(np.diff(r.n) >= 0) and 0 < r.n[-1] <= 1


def test_reference_same_seed_bitwise_and_chunked_equals_whole():
    p = SampleParams(2, 16, 0.45, variant="random_thresholds", M=1.2, gamma_max=0.6, dgamma=0.02,
                     avalanches=True, snapshots=(0.3, 0.6))
    a, b = reference_run(p, 9), reference_run(p, 9)
    sim = ReferenceSimulation(p, 9)
    for g in (0.1, 0.1, 0.33, 0.5):
        sim.advance(g)
    sim.advance()
    c = sim.result()
    for r in (b, c):
        for name in ("sigma", "n", "snapshot_counts", "avalanches"):
            assert getattr(a, name).tobytes() == getattr(r, name).tobytes(), name
        assert (a.dsig_max, a.dn_max, a.counters) == (r.dsig_max, r.dn_max, r.counters)
    assert reference_run(p, 10).sigma.tobytes() != a.sigma.tobytes()


def test_grid_curve_is_linear_with_unit_slope_between_avalanches():
    p = SampleParams(2, 16, 0.3, gamma_max=0.6, dgamma=0.01, avalanches=True)
    r = reference_run(p, 2)
    av = r.avalanches["gamma"]
    quiet = [k for k in range(p.K) if not np.any((av > r.gamma[k]) & (av <= r.gamma[k + 1]))]
    assert len(quiet) > 10
    for k in quiet:
        assert r.sigma[k + 1] - r.sigma[k] == pytest.approx(p.dgamma, abs=1e-12)
        assert r.n[k + 1] == r.n[k]
    loud = [k for k in range(p.K) if k not in quiet]
    assert any(r.sigma[k + 1] - r.sigma[k] < p.dgamma - 1e-6 for k in loud)


def test_snapshot_and_avalanche_log_add_up():
    p = SampleParams(2, 12, 0.6, gamma_max=0.5, dgamma=0.05, avalanches=True, snapshots=(0.2, 0.5))
    r = reference_run(p, 4)
    assert r.snapshot_counts.shape == (2, 12, 12) and r.snapshot_counts.dtype == np.int32
    assert r.snapshot_counts[-1].sum() == r.counters["events"] == r.avalanches["events"].sum()
    early = r.avalanches["gamma"] <= 0.2
    assert r.snapshot_counts[0].sum() == r.avalanches["events"][early].sum()
    i = int(np.argmax(r.avalanches["dsig"]))
    assert (r.dsig_max, r.gamma_at_dsig_max) == (r.avalanches["dsig"][i], r.avalanches["gamma"][i])
    assert r.dn_max == r.avalanches["dn"].max()


def test_runaway_avalanche_raises_at_step_limit():
    p = SampleParams(2, 16, 1e-3, gamma_max=1.0, max_avalanche_steps=2)
    with pytest.raises(RuntimeError, match="max_avalanche_steps"):
        reference_run(p, 1)


def test_gamma_max_zero_records_only_the_start():
    p = SampleParams(2, 8, 0.3, gamma_max=0.0)
    r = reference_run(p, 1)
    assert r.gamma.tolist() == [0.0] and r.counters["triggers"] == 0 and r.n.tolist() == [0.0]
    assert np.isnan([r.dsig_max, r.dn_max, r.gamma_at_dsig_max, r.gamma_at_dn_max]).all()  # no avalanche


# ---- engine against reference ----------------------------------------------------------------------


def _assert_same_trajectory(e, r, tol=1e-10):
    for c in ("triggers", "steps", "events"):
        assert e.counters[c] == r.counters[c], c
    np.testing.assert_allclose(e.sigma, r.sigma, rtol=0, atol=tol)
    np.testing.assert_array_equal(e.n, r.n)
    # NaN (no avalanche at all) must match NaN
    np.testing.assert_allclose([e.dsig_max, e.gamma_at_dsig_max, e.gamma_at_dn_max],
                               [r.dsig_max, r.gamma_at_dsig_max, r.gamma_at_dn_max], rtol=0, atol=tol)
    np.testing.assert_array_equal(e.dn_max, r.dn_max)


@pytest.mark.parametrize("p", CASES, ids=_ids)
def test_engine_same_trajectory_as_reference(p):
    from hpcepm.model.engine import run

    seed = np.random.SeedSequence(21, spawn_key=(1, p.dim, p.L))
    _assert_same_trajectory(run(p, seed), reference_run(p, seed))


# ---- the benchmark script (tiny sizes only) ---------------------------------------------------------


def test_bench_micro_only_writes_json(tmp_path, capsys):
    from benchmarks import engine as bench

    out = tmp_path / "b.json"
    assert bench.main(["--no-samples", "--sizes2d", "8", "--sizes3d", "", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Micro-benchmarks" in text and "Targets" in text
    blob = json.loads(out.read_text())
    (m,) = blob["micro"]
    assert (m["dim"], m["L"], m["N"]) == (2, 8, 64)
    assert m["t_add_s"] > 0 and m["t_pyfftw_pair_s"] > 0
    assert max(m["err_sparse1_vs_numpy"], m["err_sparsek_vs_numpy"], m["err_fft_vs_numpy"]) < 1e-12
    assert {t["target"] for t in blob["targets"]} == {"sparse step of one site <= 3x a += b",
                                                        "FFT step <= 1.5x pyFFTW pair"}


@pytest.mark.parametrize("argv,word", [
    (["--sizes2d", "2"], "sizes2d"),
    (["--R", "-1"], "R must be"),
    (["--repeats", "0"], "repeats"),
    (["--sizes3d", "x"], "sizes3d"),
    (["--json", "/nonexistent-dir/b.json"], "json"),
])
def test_bench_bad_flags_exit_2_naming_the_flag(argv, word, capsys):
    from benchmarks import engine as bench

    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert word in capsys.readouterr().err


@pytest.mark.parametrize("path", ["sparse", "fft"])
@pytest.mark.parametrize("p", CASES, ids=_ids)
def test_forced_propagator_path_same_trajectory_as_reference(p, path):
    from hpcepm.model.engine import Simulation

    seed = np.random.SeedSequence(22, spawn_key=(2, p.dim, p.L))
    sim = Simulation(p, seed, switch=p.N if path == "sparse" else 0)
    sim.advance()
    e = sim.result()
    other = "fft_steps" if path == "sparse" else "sparse_steps"
    assert e.counters[other] == 0 and e.counters[f"{path}_steps"] == e.counters["steps"]
    _assert_same_trajectory(e, reference_run(p, seed))


def test_engine_snapshots_and_avalanche_log_match_reference():
    from hpcepm.model.engine import run

    p = SampleParams(3, 6, 0.45, variant="random_thresholds", M=1.1, gamma_max=0.6, dgamma=0.02,
                     avalanches=True, snapshots=(0.1, 0.35, 0.6))
    e, r = run(p, 31), reference_run(p, 31)
    _assert_same_trajectory(e, r)
    np.testing.assert_array_equal(e.snapshot_counts, r.snapshot_counts)
    for f in ("events", "sites", "dn"):
        np.testing.assert_array_equal(e.avalanches[f], r.avalanches[f])
    for f in ("gamma", "dsig"):
        np.testing.assert_allclose(e.avalanches[f], r.avalanches[f], rtol=0, atol=1e-10)


LONG = [
    SampleParams(2, 64, 0.3, gamma_max=6.0, dgamma=0.01),
    SampleParams(3, 12, 0.6, gamma_max=6.0, dgamma=0.01),
    SampleParams(2, 32, 0.45, variant="random_thresholds", M=0.8, gamma_max=6.0, dgamma=0.01),
]


@pytest.mark.slow
@pytest.mark.parametrize("p", LONG, ids=_ids)
def test_engine_and_reference_same_trajectory_on_long_runs(p):
    """Well into the steady state (more than 5 events per site, every step of the reference an FFT with its
    own kernel), the engine's trajectory is the reference's, seed by seed: same counts, curves within
    1e-9. (A statistical comparison on shared seeds would add nothing, since the trajectories coincide.)"""
    from hpcepm.model.engine import run

    for s in range(4):
        seed = np.random.SeedSequence(40, spawn_key=(p.dim, p.L, s))
        e, r = run(p, seed), reference_run(p, seed)
        assert e.counters["events"] > 5 * p.N
        assert max(e.residual_mean_stress, e.residual_line_means, r.residual_mean_stress,
                   r.residual_line_means) < 1e-9
        _assert_same_trajectory(e, r, tol=1e-9)


@pytest.mark.parametrize("cap", ["0", "1e-9"])
def test_bench_samples_table_and_json(tmp_path, capsys, cap):
    """cap 0: full reference, measured; cap 1e-9: stopped after one grid point, time extrapolated."""
    from benchmarks import engine as bench

    out = tmp_path / "b.json"
    argv = ["--sizes2d", "12", "--sizes3d", "6", "--R", "0.6", "--gamma-max", "0.4", "--dgamma", "0.05",
            "--repeats", "2", "--no-micro", "--reference-time-cap", cap, "--json", str(out)]
    assert bench.main(argv) == 0
    text = capsys.readouterr().out
    assert "Samples to gamma_max" in text and "Propagator paths" in text
    blob = json.loads(out.read_text())
    assert [(s["dim"], s["L"]) for s in blob["samples"]] == [(2, 12), (3, 6)]
    for s in blob["samples"]:
        c = s["counters"]
        assert c["steps"] == c["fft_steps"] + c["sparse_steps"] > 0 and s["deterministic"]
        assert s["ns_per_site_step"] == pytest.approx(s["wall_s"] * 1e9 / (s["N"] * c["steps"]))
        assert max(s["residual_mean_stress"], s["residual_line_means"]) < 1e-12
        ref = s["reference"]
        assert ref["extrapolated"] == (cap != "0")
        assert ref["speedup"] == pytest.approx(ref["wall_s"] / s["wall_s"])
        assert ref["gamma_reached"] == (0.4 if cap == "0" else 0.0)
        assert [p["path"] for p in s["paths"]] == ["default", "sparse", "fft"]
        for p in s["paths"]:
            assert p["finished"] and p["same_counts"] and p["dev_sigma"] < 1e-12 and p["dev_dsig_max"] < 1e-12
        assert s["paths"][1]["fft_steps"] == 0 and s["paths"][2]["sparse_steps"] == 0


def test_truncated_run_is_a_prefix_of_the_full_run():
    """The bench compares on a truncated strain range: grid values never depend on gamma_max."""
    from benchmarks.engine import truncated

    p = SampleParams(2, 12, 0.6, gamma_max=0.6, dgamma=0.05)
    q = truncated(p, 0.35)
    assert q.gamma_max == 0.35 and q.K == 7
    full, part = reference_run(p, 8), reference_run(q, 8)
    assert part.sigma.tobytes() == full.sigma[:8].tobytes() and part.n.tobytes() == full.n[:8].tobytes()


def test_bench_deviation_of_a_stopped_run_has_no_counts():
    from benchmarks.engine import deviation

    grid = np.arange(5) * 0.1
    c = {"triggers": 3, "steps": 4, "events": 9}
    ref = {"k_cmp": 4, "sigma": np.arange(5.0), "n": np.zeros(5), "counters": c, "dsig_max": 0.5,
           "dn_max": math.nan}
    eng = {"done": False, "k": 3, "sigma": np.arange(3.0) + 1e-3, "n": np.zeros(3), "counters": c,
           "dsig_max": 0.4, "dn_max": math.nan}
    d = deviation(eng, ref, grid)
    assert d["gamma_cmp"] == pytest.approx(0.2) and d["dev_sigma"] == pytest.approx(1e-3)
    assert d["same_counts"] is None and d["dev_dsig_max"] is None
    d = deviation(dict(eng, done=True, k=5, sigma=np.arange(5.0), n=np.zeros(5)), ref, grid)
    assert d["same_counts"] is True and d["dev_sigma"] == 0.0
    assert d["dev_dsig_max"] == pytest.approx(0.1) and d["dev_dn_max"] == 0.0  # NaN vs NaN: no deviation


def test_reference_gamma_is_the_strain_reached():
    p = SampleParams(2, 12, 0.6, gamma_max=0.5, dgamma=0.05)
    sim = ReferenceSimulation(p, 3)
    assert sim.advance(0.2) and sim.gamma == 0.2 and not sim.done and sim.recorded >= 5
    with pytest.raises(RuntimeError, match="advance"):
        sim.result()
    assert not sim.advance(should_stop=lambda: True) and sim.gamma >= 0.2
    assert sim.advance() and sim.done and sim.gamma == 0.5 and sim.recorded == 11
