"""Threads at the chunk edges: at 2D L = 514, the smallest lattice where every threaded split has a partial
last chunk, 2 threads give bitwise the same sample as 1 thread.

    sparse rows   N = 514^2 >= propagator.PAR_MIN_N: 514 rows in chunks of 9 (57 whole, the last of 1)
    FFT slabs     N >= fftpath.SPLIT_MIN_N: 514 rows in 31 chunks of 17 (the last of 4)
    FFT columns   258 columns in 17 chunks of 16 (the last of 2)

and the chunk counts 31 and 17 are odd, so workers.run_chunks gives the two threads unequal blocks. The
other threaded tests run whole chunks only (one row per chunk with threaded_small, or sizes that the chunk
count divides), and test_engine's two-thread test runs below PAR_MIN_N, where both counts run serially.
"""

from __future__ import annotations

import dataclasses

from test_threads import _digest, _run

from hpcepm.model import fftpath
from hpcepm.model import propagator as pr
from hpcepm.model.sample import SampleParams

L = 514


def test_partial_last_chunks_give_the_same_bits_with_two_threads():
    p = SampleParams(dim=2, L=L, R=0.3, gamma_max=0.3, dgamma=0.01)
    # A switch point of 2 sites: ~1300 sparse steps (k <= 2) and ~100 FFT steps (k > 2), ~1.5 s each run.
    one, two = _run(p, switch=2), _run(dataclasses.replace(p, threads=2), switch=2)
    c = one.result().counters
    assert c["fft_steps"] >= 50 and c["sparse_steps"] >= 500, c
    assert two.result().counters == c
    assert _digest(one) == _digest(two)
    # what made it an edge test: both threaded paths on, a partial last chunk in each phase, odd counts
    prop, plan = two.prop, two.prop._plan()
    assert L * L >= pr.PAR_MIN_N and L * L >= fftpath.SPLIT_MIN_N
    assert prop.parallel and plan.chunked and not one.prop.parallel
    assert (prop._nch, prop._chrows) == (58, 9) and L - (prop._nch - 1) * prop._chrows == 1
    assert len(plan.slabs) == 31 and plan.slabs[-1] == (510, 514)
    assert len(plan.cols) == 17 and plan.cols[-1] == (256, 258)
