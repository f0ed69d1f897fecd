"""The avalanche's steps inside numba (the engine's hot loop between two returns to Python).

Exactly the operations of engine.Simulation._python_step, in the same order (a test checks the two give
the same bits); the engine hands a step back to Python when it needs an FFT, a draw block refill, the
threshold skip rule or the step limit (status codes below). Numba's on-disk cache lives in a folder named
after a hash of every source of hpcepm/model (hpcepm/_numba.py), so an edit of sparse.py or observables.py
recompiles this loop with them.
"""

from __future__ import annotations

import numba

from .observables import count_yields
from .sparse import sparse_apply_scan
from .streams import NEW_THRESHOLD_MEAN, NEW_THRESHOLD_STD


@numba.njit(cache=True)
def avalanche_increments(s, th, offset, sites, k, eta, pos, d):
    """d[m] = sign(v)(|v| - th_j + eta[pos + m]), v = s_j + offset, j = sites[m]; returns sum(d)."""
    tot = 0.0
    for m in range(k):
        j = sites[m]
        v = s[j] + offset
        if v > 0.0:
            x = v - th[j] + eta[pos + m]
        else:
            x = -(-v - th[j] + eta[pos + m])
        d[m] = x
        tot += x
    return tot


# Status codes of _sparse_steps: why it handed the avalanche back to Python.
_DONE, _NEEDS_FFT, _NEEDS_DRAWS, _SLOW_THRESHOLD, _STEP_LIMIT = 0, 1, 2, 3, 4


@numba.njit(cache=True)
def _sparse_steps(s, th, gamma, sites, d, k, trigger_first, eta, eta_pos, zbuf, z_pos, random_th,
                  counts, line_counts, dim, L, nmax, mark, aval_id, track,
                  kern, layout, n0, n1, n2, c0, c1, c2, dk, rmin, par, nch, chrows, ccounts, tu, kstar,
                  steps, limit, dsum):
    """The avalanche's steps done without leaving numba, from a step not begun yet (sites[:k] yield in it):
    exactly the operations of Simulation._python_step, in the same order. Stops when the avalanche is over
    (_DONE) or when the next step needs the caller: an FFT step (k > kstar), a draw block refill, a new
    threshold <= 0 (the skip rule), or the step limit. Returns
    (status, k, eta_pos, z_pos, nmax, steps, events, distinct, sparse_steps, dsum)."""
    events = 0
    distinct = 0
    nsp = 0
    while True:
        if steps >= limit:
            return _STEP_LIMIT, k, eta_pos, z_pos, nmax, steps, events, distinct, nsp, dsum
        if k > kstar:
            return _NEEDS_FFT, k, eta_pos, z_pos, nmax, steps, events, distinct, nsp, dsum
        if eta_pos + k > eta.size or (random_th and z_pos + k > zbuf.size):
            return _NEEDS_DRAWS, k, eta_pos, z_pos, nmax, steps, events, distinct, nsp, dsum
        if random_th:
            for m in range(k):
                if not NEW_THRESHOLD_MEAN + NEW_THRESHOLD_STD * zbuf[z_pos + m] > 0.0:
                    return _SLOW_THRESHOLD, k, eta_pos, z_pos, nmax, steps, events, distinct, nsp, dsum
        if trigger_first:
            x = eta[eta_pos]
            d[0] = x
            trigger_first = False
        else:
            x = avalanche_increments(s, th, gamma, sites, k, eta, eta_pos, d)
        eta_pos += k
        if random_th:
            for m in range(k):
                th[sites[m]] = NEW_THRESHOLD_MEAN + NEW_THRESHOLD_STD * zbuf[z_pos + m]
            z_pos += k
        nmax, new = count_yields(sites, k, counts, line_counts, dim, L, nmax, mark, aval_id, track)
        distinct += new
        nu = sparse_apply_scan(s, kern, layout, n0, n1, n2, c0, c1, c2, dk, rmin, par, nch, chrows, ccounts,
                               tu, sites, d, k, th, gamma, sites, True)
        dsum += x
        events += k
        steps += 1
        nsp += 1
        if nu == 0:
            return _DONE, k, eta_pos, z_pos, nmax, steps, events, distinct, nsp, dsum
        k = nu
