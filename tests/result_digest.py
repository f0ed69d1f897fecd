"""sha256 of everything a Result of one sample reports (curves, maxima, initial jumps, avalanche list,
snapshots, counters): the pins of tests/test_preparation.py and tests/test_force_balanced.py.

Counters that record how the run went rather than what it computed (Output.run: sparse_events) stay out:
they are pinned by their own tests (tests/test_records.py), and a new one must not move these pins."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from hpcepm.model.outputs import declared
from hpcepm.model.sample import Result

RUN_COUNTERS = frozenset(o.name for o in declared() if o.source == "counter" and o.run)


def result_digest(r: Result) -> str:
    h = hashlib.sha256()
    for a in (r.sigma, r.n, np.array([r.dsig_max, r.dn_max, r.gamma_at_dn_max, r.gamma_at_dsig_max,
                                      r.dn_initial, r.dsig_initial]), r.avalanches, r.snapshot_counts):
        h.update(np.ascontiguousarray(a).tobytes())
    counters = {k: v for k, v in r.counters.items() if k not in RUN_COUNTERS}
    h.update(json.dumps(counters, sort_keys=True).encode())
    return h.hexdigest()
