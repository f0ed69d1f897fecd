"""Initial states: exact P0 sampling, force-balanced invariants, random thresholds, dispatch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, stats

from hpcepm.model import initial
from hpcepm.model.initial import (
    R_SWITCH,
    acceptance_rate,
    force_balanced_copula_stresses,
    force_balanced_stresses,
    initial_state,
    p0_density,
    p0_normalization,
    random_thresholds,
    standard_stresses,
)
from hpcepm.model.sample import SampleParams

N_CHI2 = 400_000


def _rng(seed: int = 12345) -> np.random.Generator:
    return np.random.default_rng(seed)


def _bin_probabilities(edges: np.ndarray, R: float) -> np.ndarray:
    """P0 mass of each bin by numerical quadrature (normalized by quadrature over (-1, 1))."""
    Z = integrate.quad(p0_density, -1.0, 1.0, args=(R,), epsabs=0, epsrel=1e-12, limit=200)[0]
    mass = [
        integrate.quad(p0_density, a, b, args=(R,), epsabs=0, epsrel=1e-12, limit=200)[0]
        for a, b in zip(edges[:-1], edges[1:], strict=True)
    ]
    return np.array(mass) / Z


def _chi2_pvalue(x: np.ndarray, R: float) -> float:
    """Chi-square goodness of fit of x against P0(R): 40 bins on [-a, a], a = min(1, 5R), open tails
    merged so that every bin expects >= 20 counts."""
    a = min(1.0, 5.0 * R)
    edges = np.linspace(-a, a, 41)
    if a < 1.0:
        edges = np.concatenate([[-1.0], edges, [1.0]])
    prob = _bin_probabilities(edges, R)
    counts = np.histogram(x, bins=edges)[0].astype(float)
    assert counts.sum() == x.size  # every sample in (-1, 1)
    exp = prob * x.size
    merged_c, merged_e, c_acc, e_acc = [], [], 0.0, 0.0
    for c, e in zip(counts, exp, strict=True):
        c_acc, e_acc = c_acc + c, e_acc + e
        if e_acc >= 20:
            merged_c.append(c_acc)
            merged_e.append(e_acc)
            c_acc = e_acc = 0.0
    merged_c[-1] += c_acc
    merged_e[-1] += e_acc
    merged_c, merged_e = np.array(merged_c), np.array(merged_e)
    chi2 = float(np.sum((merged_c - merged_e) ** 2 / merged_e))
    return float(stats.chi2.sf(chi2, merged_c.size - 1))


# --- standard_stresses -----------------------------------------------------------------------------


@pytest.mark.parametrize("R", [0.05, 0.3, 0.5, 0.6, 1.0, 5.0])
def test_p0_histogram_chi_square(R: float) -> None:
    # 0.5 and 0.6 sit either side of R_SWITCH: both proposals are checked.
    x = standard_stresses(_rng(), (N_CHI2,), R)
    assert _chi2_pvalue(x, R) > 1e-3


@pytest.mark.parametrize("R, wrong", [(0.05, 0.055), (0.3, 0.33), (1.0, 1.1), (5.0, 2.5)])
def test_p0_chi_square_rejects_wrong_R(R: float, wrong: float) -> None:
    # Negative control: the same test must reject samples of a different R. At R = 5, P0 is nearly
    # (1 - s^2) and R * 1.1 is out of reach of 4e5 samples (p ~ 0.3), hence R / 2 there.
    x = standard_stresses(_rng(), (N_CHI2,), R)
    assert _chi2_pvalue(x, wrong) < 1e-6


def test_p0_normalization_closed_form() -> None:
    for R in (1e-3, 0.05, 0.3, R_SWITCH, 1.0, 5.0):
        quad = integrate.quad(p0_density, -1, 1, args=(R,), epsabs=0, epsrel=1e-13, limit=200)[0]
        assert p0_normalization(R) == pytest.approx(quad, rel=1e-10)


def test_acceptance_rate_formula_matches_measurement(monkeypatch: pytest.MonkeyPatch) -> None:
    # Count proposals drawn; the measured acceptance must match Z/(sqrt(2 pi) R) or 3Z/4.
    for R in (0.3, 1.0):
        drawn = [0]
        name = "_gaussian_proposal" if R < R_SWITCH else "_parabolic_proposal"
        orig = getattr(initial, name)

        def counting(rng, m, R_, orig=orig, drawn=drawn):
            drawn[0] += m
            return orig(rng, m, R_)

        monkeypatch.setattr(initial, name, counting)
        n = 200_000
        standard_stresses(_rng(), (n,), R)
        assert n / drawn[0] == pytest.approx(acceptance_rate(R), abs=5e-3)
        monkeypatch.undo()


def test_acceptance_rate_minimum_at_switch() -> None:
    Rs = np.geomspace(1e-3, 1e3, 400)
    rates = np.array([acceptance_rate(R) for R in Rs if R < 30])  # closed form Z cancels beyond ~30
    assert rates.min() > 0.746
    assert acceptance_rate(R_SWITCH * (1 - 1e-12)) == pytest.approx(acceptance_rate(R_SWITCH), rel=1e-9)


@pytest.mark.parametrize("R", [1e-3, 0.05, 0.3, 1.0, 5.0, 1e3])
def test_standard_stresses_strictly_inside(R: float) -> None:
    x = standard_stresses(_rng(), (256, 256), R)
    assert x.dtype == np.float64 and x.flags.c_contiguous and x.shape == (256, 256)
    assert np.all(np.abs(x) < 1.0)


def test_tiny_R_has_std_R() -> None:
    # P0 -> N(0, R^2) as R -> 0: Var = R^2 (1 - 2 R^2 + O(R^4)).
    x = standard_stresses(_rng(), (200_000,), 1e-3)
    assert np.std(x) / 1e-3 == pytest.approx(1.0, abs=0.01)
    assert abs(np.mean(x)) < 1e-5


def test_large_R_variance() -> None:
    # R -> inf: P0 -> (3/4)(1 - s^2), Var = 1/5.
    x = standard_stresses(_rng(), (200_000,), 1e3)
    assert np.var(x) == pytest.approx(0.2, abs=0.003)


def test_standard_stresses_deterministic_and_block_convention() -> None:
    shape = (1100, 1000)  # spans two sampling blocks
    a = standard_stresses(_rng(7), shape, 0.3)
    b = standard_stresses(_rng(7), shape, 0.3)
    assert np.array_equal(a, b)
    # First block is drawn before anything of the second one.
    first = standard_stresses(_rng(7), (1 << 20,), 0.3)
    assert np.array_equal(a.ravel()[: 1 << 20], first)
    assert not np.array_equal(standard_stresses(_rng(8), shape, 0.3), a)


# --- force_balanced_copula_stresses (variant force_balanced_copula) ----------------------------------------


def _line_sums(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    axes = range(x.ndim)
    return (
        x.sum(axis=tuple(a for a in axes if a != 0)),
        x.sum(axis=tuple(a for a in axes if a != 1)),
    )


@pytest.mark.parametrize("shape", [(4, 4), (5, 5), (7, 7), (64, 64), (4, 4, 4), (5, 5, 5), (16, 16, 16)])
@pytest.mark.parametrize("R", [0.1, 0.3, 0.6, 1.0, 5.0])
def test_force_balanced_copula_line_sums_are_zero(shape: tuple[int, ...], R: float) -> None:
    # Convention: every x-line and y-line sum (2D rows/columns, 3D x-/y-planes) is 0, so mean = 0.
    x = force_balanced_copula_stresses(_rng(), shape, R)
    assert x.dtype == np.float64 and x.flags.c_contiguous and x.shape == shape
    assert np.all(np.abs(x) < 1.0)
    line_size = x.size // shape[0]
    scale = line_size * max(float(np.std(x)), 1e-300)
    for sums in _line_sums(x):
        assert np.max(np.abs(sums)) <= 1e-12 * scale
    assert abs(float(np.mean(x))) <= 1e-14


def test_force_balanced_copula_3d_z_planes_free() -> None:
    x = force_balanced_copula_stresses(_rng(), (8, 8, 8), 0.2)
    z_sums = x.sum(axis=(0, 1))
    assert np.ptp(z_sums) > 1e-3


def _p0_std(R: float) -> float:
    Z = integrate.quad(p0_density, -1.0, 1.0, args=(R,), epsabs=0, epsrel=1e-12)[0]
    m2 = integrate.quad(lambda s: s * s * p0_density(s, R), -1.0, 1.0, epsabs=0, epsrel=1e-12)[0]
    return math.sqrt(m2 / Z)


def _p0_cdf(R: float):
    grid = np.linspace(-1.0, 1.0, 4001)
    dens = p0_density(grid, R)
    cdf = np.concatenate(([0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(grid))))
    cdf /= cdf[-1]
    return lambda v: np.interp(v, grid, cdf)


@pytest.mark.parametrize("shape", [(128, 128), (24, 24, 24)])
@pytest.mark.parametrize("R", [0.05, 0.1, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 3.0])
def test_force_balanced_copula_std_is_std_of_P0(shape: tuple[int, ...], R: float) -> None:
    # Convention: the one-site law is P0(R) of the standard start, so std = std(P0(R)) (within 2%),
    # which is R (1 - R^2 + ...) for small R: std = R within 2% for R <= 0.1.
    x = force_balanced_copula_stresses(_rng(), shape, R)
    assert np.std(x) / _p0_std(R) == pytest.approx(1.0, abs=0.02)
    if R <= 0.1:
        assert np.std(x) / R == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize("R", [0.3, 0.6, 1.0])
def test_force_balanced_copula_one_site_law_is_P0(R: float) -> None:
    # Kolmogorov-Smirnov against P0(R) (the old clipped construction: p ~ 0 at R = 0.6 and 1).
    x = force_balanced_copula_stresses(_rng(2), (256, 256), R).ravel()
    assert stats.kstest(x, _p0_cdf(R)).pvalue > 0.01


@pytest.mark.parametrize("R", [0.6, 1.0, 5.0])
def test_force_balanced_copula_no_pile_up_at_threshold(R: float) -> None:
    # The sites within 0.01 of a threshold are as few as P0 puts there (1e-4 of them at R = 1), not the
    # ~30% that clipping piled at |sigma| = 0.999.
    x = force_balanced_copula_stresses(_rng(4), (256, 256), R)
    expected = 2.0 * (1.0 - float(_p0_cdf(R)(0.99)))
    assert np.max(np.abs(x)) < 1.0
    assert np.mean(np.abs(x) > 0.99) <= 3.0 * expected + 5.0 / x.size


def test_force_balanced_copula_small_R_is_balanced_gaussian() -> None:
    # For small R the map T is linear: sigma = R c P z, P = double centering, c = 1/sqrt(1 - (Lx+Ly-1)/N).
    R = 0.002
    shape = (6, 9)
    z = _rng(3).standard_normal(shape)
    p = z - z.mean(axis=1, keepdims=True) - z.mean(axis=0, keepdims=True) + z.mean()
    c = 1.0 / math.sqrt(1.0 - (6 + 9 - 1) / 54)
    np.testing.assert_allclose(force_balanced_copula_stresses(_rng(3), shape, R), R * c * p, rtol=0,
                               atol=1e-3 * R)


def test_force_balanced_copula_is_gaussian_for_small_R() -> None:
    x = force_balanced_copula_stresses(_rng(), (256, 256), 0.05).ravel()
    assert stats.kurtosis(x) == pytest.approx(0.0, abs=0.1)


def test_force_balanced_copula_deterministic() -> None:
    a = force_balanced_copula_stresses(_rng(5), (33, 33), 0.8)
    assert np.array_equal(a, force_balanced_copula_stresses(_rng(5), (33, 33), 0.8))


@pytest.mark.parametrize("shape", [(16,), (4, 4, 4, 4), (1, 8), (8, 1, 8)])
def test_force_balanced_copula_rejects_shapes(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="shape"):
        force_balanced_copula_stresses(_rng(), shape, 0.3)


# --- random_thresholds -----------------------------------------------------------------------------


@pytest.mark.parametrize("M", [0.6, 1.0, 2.0])
def test_random_thresholds_mean_std(M: float) -> None:
    th = random_thresholds(_rng(), (100_000,), M)
    assert np.all(th > 0)
    assert np.mean(th) == pytest.approx(M, abs=0.002)
    assert np.std(th) == pytest.approx(0.1, rel=0.02)


def test_random_thresholds_truncated_at_zero() -> None:
    # M comparable to std: half the draws are redrawn; the result is Normal(M, std^2) conditioned on > 0.
    M, std = 0.02, 0.1
    th = random_thresholds(_rng(), (100_000,), M, std)
    assert np.all(th > 0)
    ref = stats.truncnorm(-M / std, np.inf, loc=M, scale=std)
    assert stats.kstest(th, ref.cdf).pvalue > 1e-3


def test_random_thresholds_deterministic() -> None:
    a = random_thresholds(_rng(1), (50, 50), 0.05)
    assert np.array_equal(a, random_thresholds(_rng(1), (50, 50), 0.05))


# --- initial_state ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        dict(dim=2, L=16, R=0.3),
        dict(dim=3, L=5, R=0.3),
        dict(dim=2, L=9, R=0.7, variant="force_balanced_copula"),
        dict(dim=3, L=4, R=0.7, variant="force_balanced_copula"),
        dict(dim=2, L=9, R=0.2, variant="force_balanced"),
        dict(dim=3, L=4, R=0.2, variant="force_balanced"),
        dict(dim=2, L=16, R=0.45, variant="random_thresholds", M=0.8),
    ],
)
def test_initial_state_shapes_and_dtypes(kw: dict) -> None:
    p = SampleParams(**kw)
    sigma, th = initial_state(p, _rng())
    for a in (sigma, th):
        assert a.shape == (p.L,) * p.dim and a.dtype == np.float64 and a.flags.c_contiguous
    assert np.all(np.abs(sigma) < 1.0)
    if p.variant == "random_thresholds":
        assert np.all(th > 0) and np.ptp(th) > 0
    else:
        assert np.all(th == 1.0)


def test_initial_state_draw_order() -> None:
    # Stresses first, then thresholds, all from the one rng.
    p = SampleParams(dim=2, L=12, R=0.45, variant="random_thresholds", M=1.2)
    sigma, th = initial_state(p, _rng(9))
    rng = _rng(9)
    assert np.array_equal(sigma, standard_stresses(rng, (12, 12), 0.45))
    assert np.array_equal(th, random_thresholds(rng, (12, 12), 1.2))
    p = SampleParams(dim=3, L=6, R=0.4, variant="force_balanced")
    assert np.array_equal(initial_state(p, _rng(9))[0], force_balanced_stresses(_rng(9), (6, 6, 6), 0.4))
    p = SampleParams(dim=3, L=6, R=0.4, variant="force_balanced_copula")
    assert np.array_equal(initial_state(p, _rng(9))[0],
                          force_balanced_copula_stresses(_rng(9), (6, 6, 6), 0.4))
    p = SampleParams(dim=2, L=6, R=0.4)
    assert np.array_equal(initial_state(p, _rng(9))[0], standard_stresses(_rng(9), (6, 6), 0.4))


def test_initial_state_deterministic() -> None:
    p = SampleParams(dim=2, L=20, R=0.45, variant="random_thresholds", M=0.7)
    a, b = initial_state(p, _rng(4)), initial_state(p, _rng(4))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


# --- invalid inputs --------------------------------------------------------------------------------


@pytest.mark.parametrize("R", [0, -0.1, math.nan, math.inf, "0.3", True, None])
@pytest.mark.parametrize("fn", [standard_stresses, force_balanced_stresses, force_balanced_copula_stresses])
def test_invalid_R(fn, R) -> None:
    with pytest.raises(ValueError, match="R must"):
        fn(_rng(), (4, 4), R)


@pytest.mark.parametrize("shape", [(), (0, 4), (4, -1), (2.5, 4), "abc", None, (True, 4)])
def test_invalid_shape(shape) -> None:
    with pytest.raises(ValueError, match="shape"):
        standard_stresses(_rng(), shape, 0.3)
    with pytest.raises(ValueError, match="shape"):
        random_thresholds(_rng(), shape, 1.0)


@pytest.mark.parametrize("M", [0, -1.0, math.nan, math.inf, None])
def test_invalid_M(M) -> None:
    with pytest.raises(ValueError, match="M must"):
        random_thresholds(_rng(), (4, 4), M)


@pytest.mark.parametrize("std", [0, -0.1, math.nan])
def test_invalid_std(std) -> None:
    with pytest.raises(ValueError, match="std must"):
        random_thresholds(_rng(), (4, 4), 1.0, std)


def test_invalid_rng_and_params() -> None:
    with pytest.raises(ValueError, match="rng"):
        standard_stresses(np.random.RandomState(0), (4, 4), 0.3)
    with pytest.raises(ValueError, match="rng"):
        initial_state(SampleParams(dim=2, L=4, R=0.3), 42)
    with pytest.raises(ValueError, match="params"):
        initial_state({"dim": 2, "L": 4, "R": 0.3}, _rng())
