"""The bootstrap of Var and chi_dis at small n (hpcepm.analysis.stats), against the exact bootstrap: the
n^n resamples (i_1 .. i_n) with replacement are equally likely, so for n <= 5 their variances can be
enumerated. A bootstrap that never draws one of the samples, or draws them with other frequencies, gives
other replicate frequencies and another error; at n = 2 it gives err(chi_dis) = 0, which the end-to-end
tests do not see.

Tolerances are 5 standard errors of the Monte Carlo estimate over B replicates (binomial for
frequencies; for a standard deviation s over B replicates of kurtosis k, SE(s) = s sqrt((k - 1) / (4 B))),
so they hold for any bootstrap seed; the seeds here are fixed, the results deterministic.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from hpcepm.analysis.reader import CampaignData
from hpcepm.analysis.stats import bootstrap_rng, bootstrap_variances, obs_stats, point_table

B = 4000


def exact_replicates(x: np.ndarray) -> np.ndarray:
    """Var (ddof=1) of every one of the n^n equally likely resamples of x."""
    n = x.size
    idx = np.array(list(itertools.product(range(n), repeat=n)))
    return np.var(x[idx], axis=1, ddof=1)


def sd_and_tolerance(x: np.ndarray, B: int) -> tuple[float, float]:
    """The exact bootstrap standard deviation of Var and 5 SE of its estimate from B replicates."""
    v = exact_replicates(x)
    sd = float(v.std())
    kurt = float(np.mean((v - v.mean()) ** 4) / v.var() ** 2)
    return sd, 5 * sd * math.sqrt((kurt - 1) / (4 * B)) + 5 * sd / B  # + a second-order term


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_every_sample_is_drawn_as_often_as_resampling_draws_it(n):
    """Column j of the identity: its resampled variance is > 0 exactly when sample j is drawn at least once
    and not n times, with probability 1 - (1 - 1/n)^n - n^-n; each sample, the last included."""
    vb = bootstrap_variances(np.eye(n), B, bootstrap_rng(0, 2, 8, 0.3))
    p = 1 - (1 - 1 / n) ** n - n ** -n
    tol = 5 * math.sqrt(p * (1 - p) / B)
    freq = (vb > 0).mean(axis=0)
    assert freq.shape == (n,)
    for j in range(n):
        assert abs(freq[j] - p) < tol, (j, freq, p, tol)


def test_two_samples_exact():
    """n = 2: a replicate's variance is 0 (both draws alike) or (x1 - x2)^2 / 2, each with probability 1/2;
    err(Var) = (x1 - x2)^2 / 4 (to O(1/B)), err(chi_dis) = N err(Var) > 0."""
    x = np.array([1.0, 4.0])
    vb = bootstrap_variances(x[:, None], B, bootstrap_rng(0, 2, 8, 0.3))[:, 0]
    assert set(np.unique(vb).tolist()) == {0.0, 4.5}
    assert abs((vb > 0).mean() - 0.5) < 5 * math.sqrt(0.25 / B)
    s = obs_stats(x, 64, vb)
    assert s.var == 4.5 and s.var_err == pytest.approx(2.25, rel=0.01)
    assert s.chi_err == 64 * s.var_err


@pytest.mark.parametrize("x", [[0.0, 1.0, 3.0], [1.0, 2.0, 4.0, 8.0], [0.3, -1.0, 2.0, 0.5, 7.0]],
                         ids=["n3", "n4", "n5"])
def test_error_equals_the_exact_bootstrap(x):
    x = np.asarray(x)
    sd, tol = sd_and_tolerance(x, B)
    vb = bootstrap_variances(x[:, None], B, bootstrap_rng(1, 2, 8, 0.3))[:, 0]
    s = obs_stats(x, 100, vb)
    assert abs(s.var_err - sd) < tol, (s.var_err, sd, tol)
    v = exact_replicates(x)
    assert abs(vb.mean() - v.mean()) < 5 * v.std() / math.sqrt(B)  # replicate mean: (n - 1) / n Var
    assert s.chi_err == pytest.approx(100 * s.var_err, rel=1e-12)


def _campaign(samples: dict[tuple[int, float], list[tuple[float, float]]]) -> CampaignData:
    """A CampaignData of done tasks: per (L, R), the (dn_max, dsig_max) of its samples."""
    rows = [(L, R, i, dn, ds) for (L, R), xs in samples.items() for i, (dn, ds) in enumerate(xs)]
    n, K = len(rows), 3
    col = np.array
    return CampaignData(
        paths=["synthetic"], job_hash="0" * 64, job_name="t", variant="standard", gamma=np.linspace(0, 1, K),
        dim=np.full(n, 2), L=col([r[0] for r in rows]), R=col([r[1] for r in rows]), M=np.full(n, np.nan),
        sample=col([r[2] for r in rows]), status=np.ones(n, dtype=np.int64), cpu_s=np.ones(n),
        wall_s=np.ones(n), dn_max=col([r[3] for r in rows], dtype=float),
        dsig_max=col([r[4] for r in rows], dtype=float), gamma_at_dn_max=np.full(n, 0.5),
        gamma_at_dsig_max=np.full(n, 0.5), sigma=np.zeros((n, K)), n=np.zeros((n, K)),
    )


def test_point_table_errors_at_two_and_three_samples():
    """The point table's err(chi_dis) at n = 2 and n = 3 is N times the exact bootstrap standard deviation
    (not 0), for both observables."""
    c = _campaign({(8, 0.3): [(3.0, 0.1), (5.0, 0.4)], (8, 0.6): [(1.0, 0.2), (2.0, 0.0), (6.0, 0.9)]})
    pts = point_table(c, bootstrap=B, seed=0)
    assert [(p.L, p.R, p.n_done) for p in pts] == [(8, 0.3, 2), (8, 0.6, 3)]
    for p, xs in zip(pts, ([(3.0, 0.1), (5.0, 0.4)], [(1.0, 0.2), (2.0, 0.0), (6.0, 0.9)]), strict=True):
        for j, name in enumerate(("dn_max", "dsig_max")):
            x = np.array([v[j] for v in xs])
            o = p.obs[name]
            assert o.chi == pytest.approx(64 * np.var(x, ddof=1), rel=1e-12)
            if x.size == 2:
                want, tol = np.var(x, ddof=1) / 2, 0.01 * np.var(x, ddof=1) / 2
            else:
                want, tol = sd_and_tolerance(x, B)
            assert o.chi_err > 0 and abs(o.chi_err - 64 * want) < 64 * tol, (name, o.chi_err, 64 * want)
