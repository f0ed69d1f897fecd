"""sha256 of everything a Result of one sample reports (curves, maxima, initial jumps, avalanche list,
snapshots, counters): the pins of tests/test_preparation.py and tests/test_force_balanced.py."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from hpcepm.model.sample import Result


def result_digest(r: Result) -> str:
    h = hashlib.sha256()
    for a in (r.sigma, r.n, np.array([r.dsig_max, r.dn_max, r.gamma_at_dn_max, r.gamma_at_dsig_max,
                                      r.dn_initial, r.dsig_initial]), r.avalanches, r.snapshot_counts):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(json.dumps(r.counters, sort_keys=True).encode())
    return h.hexdigest()
