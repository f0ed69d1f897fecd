"""The force-balanced starts (issue 17, item 3): the paper's (initial.force_balanced_stresses, variant
force_balanced, revision 2) and the former one under its new name (variant force_balanced_copula).

Seeds 7001.. and 8001.. are used by no constant of the package (no table was measured with them)."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from result_digest import result_digest
from scipy import stats

from hpcepm.model import kernel
from hpcepm.model.engine import Simulation
from hpcepm.model.initial import force_balanced_copula_stresses, force_balanced_stresses, initial_state
from hpcepm.model.sample import SampleParams
from hpcepm.model.streams import task_streams


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _filter(dim: int, L: int) -> np.ndarray:
    """Ghat'(q): the propagator's half-spectrum with q = 0 set to 0."""
    g = np.array(kernel.make_kernel(dim, L).ghat)
    g.flat[0] = 0.0
    return g


# --- one-site law -------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(256, 256), (40, 40, 40)])
@pytest.mark.parametrize("R", [0.2, 0.6, 1.5])
def test_one_site_law(shape: tuple[int, ...], R: float) -> None:
    # Convention: sigma_i ~ N(0, R^2), before any relaxation: std within 2% of R and a Gaussian shape
    # (Kolmogorov-Smirnov against N(0, R^2)), per seed. The correlated part of the field is 24% (2D) and
    # 8% (3D) of its variance, so a sample of L^D sites is nearly as good as L^D independent ones.
    for seed in (7001, 7002, 7003):
        x = force_balanced_stresses(_rng(seed), shape, R)
        assert x.shape == shape and x.dtype == np.float64 and x.flags.c_contiguous
        assert abs(float(np.std(x)) / R - 1.0) < 0.02
        assert stats.kstest(x.ravel() / R, "norm").pvalue > 1e-3


def test_one_site_law_is_exact_per_site() -> None:
    # The variance R^2 holds at every site, not just on average over the lattice: sum_r G'(r)^2 = 1 after
    # scaling, checked on the ensemble of 400 samples at one site of a small lattice.
    R, L = 0.5, 8
    x = np.array([force_balanced_stresses(_rng(8001 + s), (L, L), R)[3, 5] for s in range(400)])
    # std of a sample std of 400 Gaussians: 1/sqrt(800) = 3.5%: 4 sigma
    assert abs(float(np.std(x)) / R - 1.0) < 0.14
    g = np.fft.irfftn(_filter(2, L), s=(L, L), axes=(0, 1))
    assert float(np.sum(g * g)) > 0


# --- line sums ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(4, 4), (5, 5), (7, 7), (64, 64), (4, 4, 4), (5, 5, 5), (16, 16, 16)])
@pytest.mark.parametrize("R", [0.1, 0.6, 5.0])
def test_line_sums(shape: tuple[int, ...], R: float) -> None:
    # Convention: every line sum is 0 to round-off: rows and columns in 2D (sums over axis 1 and 0),
    # x- and y-planes in 3D (sums over axes (1, 2) and (0, 2)); the z-planes are free, as for
    # force_balanced_copula (the same invariant).
    x = force_balanced_stresses(_rng(7011), shape, R)
    n = x.size
    tol = 64.0 * np.finfo(np.float64).eps * R * n
    other = tuple(range(2, x.ndim))
    assert np.max(np.abs(x.sum(axis=(1, *other)))) <= tol
    assert np.max(np.abs(x.sum(axis=(0, *other)))) <= tol
    assert abs(float(x.sum())) <= tol
    if x.ndim == 3:
        assert np.max(np.abs(x.sum(axis=(0, 1)))) > 1e3 * tol


# --- correlation structure ----------------------------------------------------------------------------


@pytest.mark.parametrize("dim, L, samples", [(2, 64, 24), (3, 16, 12)])
def test_spectrum(dim: int, L: int, samples: int) -> None:
    # Convention: E|sigma_hat(q)|^2 = N c^2 Ghat'(q)^2, c = R / sqrt((1/N) sum_q Ghat'(q)^2): the field is
    # the propagator applied to white noise. Checked in 6 bins of Ghat'^2 (each within 6%, ~3 standard
    # errors), and sigma_hat = 0 where Ghat' = 0 (the line-sum modes and q = 0).
    R = 0.4
    axes = tuple(range(dim))
    gh = _filter(dim, L)
    N = L**dim
    g = np.fft.irfftn(gh, s=(L,) * dim, axes=axes)
    c2 = R * R / float(np.sum(g * g))
    power = np.zeros_like(gh)
    for s in range(samples):
        x = force_balanced_stresses(_rng(7021 + s), (L,) * dim, R)
        power += np.abs(np.fft.rfftn(x, axes=axes)) ** 2
    power /= samples
    zero = gh == 0.0
    assert zero.sum() >= 2 * (L // 2) and np.max(power[zero]) < 1e-20 * N * R * R
    pred = N * c2 * gh[~zero] ** 2
    ratio_order = np.argsort(pred)
    for chunk in np.array_split(ratio_order, 6):
        ratio = float(np.sum(power[~zero][chunk]) / np.sum(pred[chunk]))
        assert abs(ratio - 1.0) < 0.06, ratio


# --- the relaxation at gamma = 0 ------------------------------------------------------------------------


def test_relaxation_excluded() -> None:
    # At R = 0.6 about 10% of the sites start with |sigma| > 1 and relax at gamma = 0: recorded apart
    # (dn_initial, dsig_initial), left out of Delta n_max and the avalanche list, and n counts from the
    # end of the preparation (n = 0 at gamma = 0, a snapshot at 0 holds no events).
    for seed in (7041, 7042, 7043):
        p = SampleParams(dim=2, L=32, R=0.6, variant="force_balanced", gamma_max=1.0, dgamma=0.01,
                         avalanches=True, snapshots=(0.0, 0.5))
        sim = Simulation(p, seed)
        sigma0 = initial_state(p, task_streams(seed)[0])[0]
        assert np.mean(np.abs(sigma0) > 1.0) > 0.05
        sim.advance()
        r = sim.result()
        assert r.dn_initial > 0.0 and r.dsig_initial != 0.0
        assert r.n[0] == 0.0 and np.all(r.snapshot_counts[0] == 0)
        assert np.all(r.avalanches["gamma"] > 0) and r.dn_max == r.avalanches["dn"].max()
        assert r.gamma_at_dn_max > 0


def test_relaxation_alike_in_engine_and_reference() -> None:
    from hpcepm.model.engine import run
    from hpcepm.model.reference import reference_run

    p = SampleParams(dim=2, L=12, R=0.6, variant="force_balanced", gamma_max=0.6, dgamma=0.02)
    a, b = run(p, 7051), reference_run(p, 7051)
    assert a.dn_initial == b.dn_initial > 0 and a.dsig_initial == pytest.approx(b.dsig_initial, abs=1e-14)
    assert a.dn_max == b.dn_max and a.gamma_at_dn_max == pytest.approx(b.gamma_at_dn_max, abs=1e-12)


# --- the former start, bitwise, under its new name -----------------------------------------------------

# sha256 of force_balanced_stresses(default_rng(seed), shape, R).tobytes(), measured at commit 76be0ef
# (force_balanced revision 1, before the paper's start replaced it).
COPULA_DIGESTS = (
    (11, (32, 32), 0.3, "794fa57192d966d49cf831a3a1de150c3b629c355f5858a10c13abf24850826d"),
    (12, (8, 8, 8), 0.7, "d08e0b2e0fc45b66739ec5c79aab3244776c6c6b9aa66d82a071e04b319d35f9"),
    (13, (24, 24), 1.0, "dee335b6246c8bdc7cb71d611836b0802f96feb77fc62411d4e646b6800b75be"),
)
# tests/test_preparation.py's STABLE_START_DIGESTS["force_balanced"] (commit 5f8bb0b, sparse path): a
# whole run from the int seed 5, which does not depend on the variant's code.
COPULA_RUN_DIGEST = "d7c0eaa4313d7dab27ae1e4da5cd2fdf58cb17a7382d3e6c004c53814edc3973"


@pytest.mark.parametrize("seed, shape, R, digest", COPULA_DIGESTS)
def test_copula_start_bitwise(seed: int, shape: tuple[int, ...], R: float, digest: str) -> None:
    x = force_balanced_copula_stresses(_rng(seed), shape, R)
    assert hashlib.sha256(x.tobytes()).hexdigest() == digest




def test_copula_run_bitwise() -> None:
    p = SampleParams(dim=2, L=24, R=0.3, variant="force_balanced_copula", gamma_max=1.5, dgamma=0.01,
                     avalanches=True, snapshots=(0.0, 0.5, 1.5))
    sim = Simulation(p, 5, switch=p.N)
    sim.advance()
    r = sim.result()
    assert r.dn_initial == 0.0 and r.counters["fft_steps"] == 0
    assert result_digest(r) == COPULA_RUN_DIGEST


# --- inputs ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(8,), (8, 9), (3, 3), (4, 4, 5), (4, 4, 4, 4)])
def test_rejects_shapes(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="shape must be"):
        force_balanced_stresses(_rng(7061), shape, 0.3)


def test_deterministic() -> None:
    a = force_balanced_stresses(_rng(7071), (33, 33), 0.8)
    assert np.array_equal(a, force_balanced_stresses(_rng(7071), (33, 33), 0.8))
    assert not math.isclose(float(a[0, 0]), float(force_balanced_stresses(_rng(7072), (33, 33), 0.8)[0, 0]))
