"""hpcepm.model.propagator: both paths of sigma += G * d, the fused scan, the trigger, the switch point,
the kernel layouts, and float32 against float64 (thread counts: tests/test_threads.py)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hpcepm.model import fftpath
from hpcepm.model import memory as mem
from hpcepm.model import propagator as pr
from hpcepm.model.kernel import make_kernel
from hpcepm.model.memory import LAYOUT_PLANES, LAYOUT_ROWS, LAYOUT_ROWS2
from hpcepm.model.propagator import Propagator, switch_point

SHAPES = [(2, 4), (2, 7), (2, 32), (3, 4), (3, 5), (3, 8)]
ids = [f"D{d}L{L}" for d, L in SHAPES]


def _reference_add(kern, s, sites, d):
    """Plain numpy.fft convolution (the yardstick)."""
    inc = np.zeros(kern.N)
    np.add.at(inc, sites, d)
    shape, axes = kern.shape, tuple(range(kern.dim))
    conv = np.fft.irfftn(np.fft.rfftn(inc.reshape(shape), axes=axes) * kern.ghat, s=shape, axes=axes)
    return s + conv.ravel()


@pytest.mark.parametrize(("dim", "L"), SHAPES, ids=ids)
@pytest.mark.parametrize("k", [1, 3, 40])
def test_sparse_and_fft_agree_to_1e12_and_match_numpy(dim, L, k):
    kern = make_kernel(dim, L)
    prop = Propagator(kern)
    rng = np.random.default_rng(k * 100 + L)
    s0 = rng.uniform(-1, 1, kern.N)
    sites = np.sort(rng.choice(kern.N, size=min(k, kern.N), replace=False)).astype(np.int64)
    d = rng.exponential(size=sites.size)
    a, b = s0.copy(), s0.copy()
    prop.apply_sparse(a, sites, d, sites.size)
    prop.apply_fft(b, sites, d, sites.size)
    ref = _reference_add(kern, s0, sites, d)
    assert np.abs(a - b).max() < 1e-12
    assert np.abs(a - ref).max() < 1e-12


@pytest.mark.parametrize("path", ["apply_sparse", "apply_fft"])
def test_duplicate_sites_add_up(path):
    kern = make_kernel(2, 8)
    prop = Propagator(kern)
    s = np.zeros(kern.N)
    sites = np.array([5, 5, 9], dtype=np.int64)
    d = np.array([0.5, 0.25, 1.0])
    getattr(prop, path)(s, sites, d, 3)
    np.testing.assert_allclose(s, _reference_add(kern, np.zeros(kern.N), sites, d), atol=1e-12, rtol=0)


@pytest.mark.parametrize("path", ["apply_sparse", "apply_fft"])
def test_row_yield_shifts_every_site_by_minus_delta_over_L(path):
    L, delta = 12, 0.37
    kern = make_kernel(2, L)
    prop = Propagator(kern)
    s = np.zeros(kern.N)
    sites = (4 * L + np.arange(L)).astype(np.int64)  # the whole row x = 4
    getattr(prop, path)(s, sites, np.full(L, delta), L)
    np.testing.assert_allclose(s, -delta / L, atol=1e-12, rtol=0)


@pytest.mark.parametrize("path", ["apply_sparse", "apply_fft"])
@pytest.mark.parametrize("axis", [0, 1])
def test_plane_yield_3d_shifts_every_site_by_minus_delta_over_L(path, axis):
    L, delta = 6, 0.8
    kern = make_kernel(3, L)
    prop = Propagator(kern)
    s = np.zeros(kern.N)
    plane = np.zeros(kern.shape, dtype=bool)
    plane[(slice(None),) * axis + (2,)] = True
    sites = np.flatnonzero(plane).astype(np.int64)
    getattr(prop, path)(s, sites, np.full(sites.size, delta), sites.size)
    np.testing.assert_allclose(s, -delta / L, atol=1e-12, rtol=0)


def test_z_plane_yield_3d_is_not_uniform():
    L = 6
    kern = make_kernel(3, L)
    s = np.zeros(kern.N)
    plane = np.zeros(kern.shape, dtype=bool)
    plane[:, :, 2] = True
    sites = np.flatnonzero(plane).astype(np.int64)
    Propagator(kern).apply_sparse(s, sites, np.ones(sites.size), sites.size)
    assert np.ptp(s) > 0.1


@pytest.mark.parametrize("path", ["apply_sparse", "apply_fft"])
@pytest.mark.parametrize(("dim", "L"), [(2, 9), (3, 6)])
def test_fused_scan_lists_unstable_sites_in_increasing_order(path, dim, L):
    kern = make_kernel(dim, L)
    prop = Propagator(kern)
    rng = np.random.default_rng(3)
    s = rng.uniform(-1.05, 1.05, kern.N)
    th = rng.uniform(0.9, 1.1, kern.N)
    offset = 0.02
    sites = np.array([3, 10], dtype=np.int64)
    d = np.array([0.4, -0.3])
    ref = _reference_add(kern, s, sites, d)
    unstable = np.full(kern.N, -1, dtype=np.int64)
    nu = getattr(prop, path)(s, sites, d, 2, th, offset, unstable)
    want = np.flatnonzero(np.abs(ref + offset) > th)
    assert nu == want.size > 0
    np.testing.assert_array_equal(unstable[:nu], want)


def test_sites_may_alias_unstable_buffer():
    kern = make_kernel(2, 10)
    rng = np.random.default_rng(4)
    s0 = rng.uniform(-1.02, 1.02, kern.N)
    th = np.ones(kern.N)
    for path in ("apply_sparse", "apply_fft"):
        prop = Propagator(kern)
        buf = np.zeros(kern.N, dtype=np.int64)
        nu0 = prop.scan(s0.copy(), th, 0.0, buf)
        d = np.full(nu0, -0.01)
        want = _reference_add(kern, s0, buf[:nu0].copy(), d)
        s = s0.copy()
        nu = getattr(prop, path)(s, buf, d, nu0, th, 0.0, buf)
        np.testing.assert_allclose(s, want, atol=1e-12, rtol=0)
        np.testing.assert_array_equal(buf[:nu], np.flatnonzero(np.abs(want) > th))


@pytest.mark.parametrize("layout", [LAYOUT_ROWS, LAYOUT_ROWS2, LAYOUT_PLANES])
def test_next_trigger_is_first_argmin_of_margin(layout):
    kern = make_kernel(2, 6)
    s = np.full(kern.N, 0.2)
    th = np.ones(kern.N)
    s[[7, 20, 30]] = 0.9  # a three-way tie: the first flat index wins
    prop = Propagator(kern, layout=layout)
    i, x = prop.next_trigger(s, th, 0.05)
    assert i == 7
    assert x == 1.0 - (0.9 + 0.05)
    prop.scan(s, th, 0.05, np.zeros(kern.N, dtype=np.int64))
    assert prop.trigger_after_scan(s, th, 0.05) == (7, x)


@pytest.mark.parametrize("path", ["apply_sparse", "apply_fft"])
@pytest.mark.parametrize(("dim", "L", "layout"), [(2, 9, LAYOUT_ROWS), (2, 9, LAYOUT_ROWS2),
                                                  (2, 9, LAYOUT_PLANES), (3, 6, LAYOUT_ROWS),
                                                  (3, 6, LAYOUT_PLANES)])
def test_trigger_after_scan_is_bitwise_the_full_argmin(path, dim, L, layout):
    """The row minima the fused scan leaves give i* = argmin(th - (s + offset)) (numpy's first index)
    and its margin bit for bit, after either path."""
    kern = make_kernel(dim, L)
    prop = Propagator(kern, layout=layout)
    rng = np.random.default_rng(11)
    th = rng.uniform(0.9, 1.1, kern.N)
    s = rng.uniform(-0.5, 0.5, kern.N)
    s[[5, 17]] = 0.95  # a tie at the minimum
    th[[5, 17]] = 1.0
    u = np.zeros(kern.N, dtype=np.int64)
    for _ in range(3):
        sites = np.sort(rng.choice(kern.N, 3, replace=False)).astype(np.int64)
        getattr(prop, path)(s, sites, rng.standard_normal(3) * 1e-3, 3, th, 0.02, u)
        margin = th - (s + 0.02)
        i = int(margin.argmin())
        assert prop.trigger_after_scan(s, th, 0.02) == (i, margin[i])
        assert prop.next_trigger(s, th, 0.02) == (i, margin[i])


def test_k_zero_apply_is_only_a_scan():
    kern = make_kernel(2, 5)
    prop = Propagator(kern)
    s = np.linspace(-1.5, 1.5, kern.N)
    u = np.zeros(kern.N, dtype=np.int64)
    nu = prop.apply_scan(s, u, np.zeros(1), 0, np.ones(kern.N), 0.0, u)
    np.testing.assert_array_equal(u[:nu], np.flatnonzero(np.abs(np.linspace(-1.5, 1.5, kern.N)) > 1))


def test_apply_picks_path_by_switch():
    kern = make_kernel(2, 8)
    sites = np.array([1], dtype=np.int64)
    d = np.array([1.0])
    for switch in (0, kern.N):
        prop = Propagator(kern, switch=switch)
        assert prop.uses_fft(1) == (switch == 0)
        s = np.zeros(kern.N)
        prop.apply(s, sites, d, 1)
        np.testing.assert_allclose(s, _reference_add(kern, np.zeros(kern.N), sites, d), atol=1e-12, rtol=0)


def test_switch_point_cost_model_formula():
    a, b, c = 2e-9, 1e-9, 4e-9
    N = 64 * 64
    assert switch_point((64, 64), constants=(a, b, c)) == int((b * np.log2(N) + c) / a)
    assert switch_point((4, 4), constants=(1.0, 0.0, 1e9)) == 16  # clamped to N
    assert switch_point((4, 4), constants=(1.0, 0.0, 0.0)) == 1  # at least one site goes sparse


# k_star of the committed cost constants (float64), worked out by hand from (a, b, c): the switch point
# depends on the shape (and precision) only, never on the thread count. Below fftpath.SPLIT_MIN_N it keeps
# hpcepm 0.1's one-thread values (float64 results there stay bitwise those of 0.1); from it on, the
# large-lattice constants: 2D L = 512: floor(6.81e-10 * 18 / 2.92e-10) = 41, L = 1024 (log2 N = 20): 46.
COMMITTED_K_STAR = {(4, 4): 5, (64, 64): 17, (128, 128): 20, (256, 256): 22, (32, 32, 32): 21,
                    (512, 512): 41, (1024, 1024): 46, (64, 64, 64): 41}


@pytest.mark.parametrize("shape", sorted(COMMITTED_K_STAR), ids=str)
def test_switch_point_of_committed_constants(shape):
    """The switch point is part of the reproducibility contract (it decides which steps are sparse):
    pinned per shape, the same for every thread count, and the Propagator (hence the engine) uses it."""
    want = COMMITTED_K_STAR[shape]
    assert switch_point(shape) == want
    for threads in (1, 2, 8):
        prop = Propagator((len(shape), shape[0]), threads)
        assert prop.k_star == want and not prop.uses_fft(want) and prop.uses_fft(want + 1)


def test_switch_point_is_a_pure_function_of_shape_and_precision():
    """k_star never depends on the thread count (so threads cannot change a result)."""
    for shape in [(64, 64), (256, 256), (32, 32, 32)]:
        for precision in ("float64", "float32"):
            k = switch_point(shape, precision)
            for threads in (1, 2, 8):
                prop = Propagator((len(shape), shape[0]), threads, precision=precision)
                assert prop.k_star == k
            assert 1 <= k <= int(np.prod(shape))
    # the 0.1 values with threads: 1 (float64 results are bitwise those of 0.1)
    assert [switch_point((L, L)) for L in (64, 128, 256)] == [17, 20, 22]


@pytest.mark.parametrize(("kw", "word"), [({"threads": 0}, "threads"), ({"threads": 1.5}, "threads"),
                                          ({"switch": -1}, "switch"), ({"switch": 2.0}, "switch"),
                                          ({"precision": "float16"}, "precision"), ({"layout": 5}, "layout")])
def test_invalid_arguments_name_the_parameter(kw, word):
    with pytest.raises(ValueError, match=word):
        Propagator(make_kernel(2, 8), **kw)


def test_calibration_constants_predict_independent_timings():
    """(a, b, c) measured on three small shapes predict step times measured here independently, on other
    shapes too, within a factor 6 (an a without its /(k - 1) is 15x off).
    a = extra seconds per site per kernel copy (from sparse steps of 9 and 1 sites); the FFT step costs
    t_sparse(1) - a N + (b log2 N + c) N (the model measure_constants fits).
    Both sides in CPU time of this process (on a machine with more runnable processes than cores, wall
    times stretch several-fold, one batch more than another: a from wall times came out 7x a_here), and
    measured interleaved, A B A B A B (constants, then the timings, three rounds), each ratio the median
    over the rounds: a burst of load inflates one round, not one side of the comparison."""
    cpu = time.process_time
    ratios: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for _ in range(3):
        a, b, c = pr.measure_constants("float64", shapes=((2, 16), (2, 32), (3, 8)), clock=cpu)
        assert a > 0 and b >= 0 and c >= 0 and b + c > 0
        for dim, L in ((2, 32), (2, 64), (3, 16)):
            prop = Propagator((dim, L), 1)
            N = prop.N
            s, th, u = np.zeros(N), np.full(N, 1e9), np.zeros(N, dtype=np.int64)
            rng = np.random.default_rng(L)
            sites = rng.choice(N, 9, replace=False).astype(np.int64)
            d = rng.standard_normal(9) * 1e-9
            reps = max(3, int(4e5 // N))
            t9 = pr.best_time(lambda: prop.apply_sparse(s, sites, d, 9, th, 0.0, u), reps, clock=cpu)  # noqa: B023
            t1 = pr.best_time(lambda: prop.apply_sparse(s, sites, d, 1, th, 0.0, u), reps, clock=cpu)  # noqa: B023
            tf = pr.best_time(lambda: prop.apply_fft(s, sites, d, 9, th, 0.0, u), max(3, reps // 10),  # noqa: B023
                              clock=cpu)
            a_here = (t9 - t1) / (8 * N)
            fft_model = t1 - a * N + (b * math.log2(N) + c) * N
            ratios.setdefault((dim, L), []).append((a_here / a, tf / fft_model))
    for shape, rs in ratios.items():
        ra, rf = np.median(np.array(rs), axis=0)
        assert 1 / 6 < ra < 6, (shape, rs)
        assert 1 / 6 < rf < 6, (shape, rs)


def test_calibrate_cli_rejects_unknown_flags(capsys):
    assert pr.main(["--bogus"]) == 2
    assert "--calibrate" in capsys.readouterr().err


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize(("dim", "L"), [(3, 4), (3, 5), (3, 9), (2, 4), (2, 7), (2, 32)])
def test_kernel_layouts_are_bitwise_the_same(dim, L, precision):
    """Plane table, doubled rows and plain rows (two segments per shifted row) add the same products in
    the same order: speed only, never a bit (the scan's lists and row minima included)."""
    kern = make_kernel(dim, L)
    dt = np.dtype(precision)
    props = [Propagator(kern, layout=lay, precision=precision)
             for lay in (LAYOUT_PLANES, LAYOUT_ROWS2, LAYOUT_ROWS)]
    rng = np.random.default_rng(L)
    s0 = rng.uniform(-1.01, 1.01, kern.N).astype(dt)
    th = np.ones(kern.N, dtype=dt)
    for k in (1, 4, min(30, kern.N)):
        sites = np.sort(rng.choice(kern.N, k, replace=False)).astype(np.int64)
        d = rng.standard_normal(k)
        outs = []
        for prop in props:
            a, u = s0.copy(), np.zeros(kern.N, dtype=np.int64)
            nu = prop.apply_sparse(a, sites, d, k, th, 0.1, u)
            outs.append((a.tobytes(), u[:nu].tobytes(), prop.trigger_after_scan(a, th, 0.1)))
            b = s0.copy()
            prop.apply_sparse(b, sites, d, k)  # the add without the scan
            assert b.tobytes() == a.tobytes()
        assert outs[0] == outs[1] == outs[2]


def test_layout_choice_by_size():
    """Plane table for small lattices (2D L < 128, 3D while 2 L N entries fit the cap), doubled rows while
    they are <= 512 KiB, the kernel itself above: at the paper's sizes no table beyond the kernel."""
    assert mem.choose_layout(2, 64) == LAYOUT_PLANES
    assert mem.choose_layout(2, 128) == LAYOUT_ROWS2
    assert mem.choose_layout(2, 256) == LAYOUT_ROWS
    assert mem.choose_layout(2, 256, "float32") == LAYOUT_ROWS2
    assert mem.choose_layout(2, 1024, "float32") == LAYOUT_ROWS
    assert mem.choose_layout(3, 32) == mem.choose_layout(3, 40, "float32") == LAYOUT_PLANES
    assert mem.choose_layout(3, 40) == mem.choose_layout(3, 48, "float32") == LAYOUT_ROWS  # > 32 MiB
    assert mem.choose_layout(3, 64) == mem.choose_layout(3, 96, "float32") == LAYOUT_ROWS
    for dim, L in ((2, 16), (2, 127), (2, 1024), (3, 8), (3, 40), (3, 64), (3, 164)):  # <= hpcepm 0.1
        for precision in ("float64", "float32"):
            assert mem.engine_bytes(dim, L, precision)["total"] <= _bytes_01(dim, L)
    assert Propagator((2, 16)).layout == LAYOUT_PLANES


def _bytes_01(dim: int, L: int) -> int:
    """What an hpcepm 0.1 engine held: s, th, d, margin (float64), sites (int64), eta block max(N, 4096),
    yield counts (int32), kernel g and Ghat, doubled rows or plane table (128 MiB cap as then), FFT real
    input and output, complex buffer and the doubled Ghat / N."""
    N, n_half = L**dim, L ** (dim - 1) * (L // 2 + 1)
    table = 2 * L * N * 8 if 2 * L * N * 8 <= 128 << 20 and (dim == 3 or L < 128) else 2 * N * 8
    return 40 * N + 8 * max(N, 4096) + 4 * N + 8 * N + 8 * n_half + table + 16 * N + 16 * n_half + 16 * n_half


@pytest.mark.parametrize(("dim", "L"), [(2, 32), (2, 33), (3, 8)])
def test_float32_propagator_matches_float64_to_float32_rounding(dim, L):
    """float32: s, th, kernel and FFT in float32 (adds in float32, scan and margins in float64): one step
    agrees with float64 to a few float32 ulps of the field, on both paths."""
    kern = make_kernel(dim, L)
    rng = np.random.default_rng(2)
    s0 = rng.uniform(-1, 1, kern.N)
    sites = np.sort(rng.choice(kern.N, 12, replace=False)).astype(np.int64)
    d = rng.exponential(size=12)
    for path in ("apply_sparse", "apply_fft"):
        a = s0.copy()
        getattr(Propagator(kern), path)(a, sites, d, 12)
        b = s0.astype(np.float32)
        getattr(Propagator(kern, precision="float32"), path)(b, sites, d, 12)
        assert b.dtype == np.float32
        assert np.abs(b - a).max() < 1e-6 * (1 + np.abs(d).sum())
    with pytest.raises(ValueError, match="float32"):
        Propagator(kern, precision="float32").apply_sparse(s0, sites, d, 12)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize(("dim", "L"), [(2, 24), (2, 21), (3, 10)])
def test_chunked_fft_same_bits_for_every_thread_count(monkeypatch, dim, L, precision):
    """From fftpath.SPLIT_MIN_N sites the FFT runs as slab chunks, then column chunks, each chunk by its
    own single-threaded FFTW plan: the same bits for 1, 2 or 3 threads and step after step (the real
    buffer is left zeroed), and the whole-lattice plans' result to rounding."""
    kern = make_kernel(dim, L)
    dt = np.dtype(precision)
    whole = fftpath.FFTPlan(kern, precision)
    monkeypatch.setattr(fftpath, "SPLIT_MIN_N", 1)
    monkeypatch.setattr(fftpath, "CHUNKS", 5)
    chunked = fftpath.FFTPlan(kern, precision)
    assert not whole.chunked and chunked.chunked and len(chunked.slabs) > 1 and len(chunked.cols) > 1
    rng = np.random.default_rng(L)
    s0 = rng.uniform(-1.02, 1.02, kern.N).astype(dt)
    th = np.ones(kern.N, dtype=dt)
    sites = np.sort(rng.choice(kern.N, 40, replace=False)).astype(np.int64)
    d = rng.standard_normal(40)

    def step(plan, threads):
        s, u, rmin = s0.copy(), np.zeros(kern.N, dtype=np.int64), np.zeros(kern.N // L)
        nu = plan.apply(s, sites, d, 40, th, 0.0, 0.05, u, rmin, L, True, threads)
        assert not plan.rin.any()
        return s, u[:nu], rmin

    ref = step(chunked, 1)
    for threads in (1, 2, 3):
        got = step(chunked, threads)
        assert all(a.tobytes() == b.tobytes() for a, b in zip(got, ref, strict=True))
    s_whole, u_whole, _ = step(whole, 1)
    tol = 1e-12 if precision == "float64" else 1e-5
    assert np.abs(s_whole.astype(float) - ref[0]).max() < tol


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize(("dim", "L", "layout"), [(2, 12, LAYOUT_PLANES), (2, 12, LAYOUT_ROWS),
                                                  (3, 6, LAYOUT_ROWS2)])
def test_uniform_threshold_shortcut_is_bitwise_the_array(dim, L, layout, precision):
    """uniform_threshold = t (every th_j == t, as in the standard variant) skips reading th in the adds
    and scans: the same sums, lists and row minima as reading th."""
    kern = make_kernel(dim, L)
    dt = np.dtype(precision)
    rng = np.random.default_rng(7)
    s0 = rng.uniform(-1.02, 1.02, kern.N).astype(dt)
    th = np.ones(kern.N, dtype=dt)
    sites = np.sort(rng.choice(kern.N, 5, replace=False)).astype(np.int64)
    d = rng.standard_normal(5) * 0.1
    out = []
    for tu in (0.0, 1.0):
        prop = Propagator(kern, layout=layout, precision=precision)
        prop.uniform_threshold = tu
        for path in ("apply_sparse", "apply_fft", "scan"):
            s, u = s0.copy(), np.zeros(kern.N, dtype=np.int64)
            if path == "scan":
                nu = prop.scan(s, th, 0.03, u)
            else:
                nu = getattr(prop, path)(s, sites, d, 5, th, 0.03, u)
            out.append((path, s.tobytes(), u[:nu].tobytes(), prop.rmin.tobytes()))
    assert out[:3] == out[3:]
