"""The lazy path under the real campaign (mpirun, HDF5, checkpoints): a kill -9 of the whole run after a
periodic checkpoint (pending events, deferred segments), then a rerun, gives the row of an uninterrupted
run bit for bit."""

from __future__ import annotations

import time

import mpi_helpers as mh
import numpy as np
import pytest
from test_campaign import assert_rows_equal, ok, write

from hpcepm.model.paths import LAZY_MIN_L, chooses_lazy
from hpcepm.results import hdf5 as st

LAZY_JOB = """name: lazy
variant: standard
seed: 5
gamma_max: 1.0
dgamma: 0.02
threads: 1
output: {output}
ensembles:
  - dim: 3
    L: [LAZY_L]
    R: [0.45]
    samples: 1
""".replace("LAZY_L", str(LAZY_MIN_L[3]))


@pytest.mark.mpi
@pytest.mark.slow
def test_lazy_periodic_checkpoint_survives_kill9(tmp_path):
    assert chooses_lazy(3, LAZY_MIN_L[3], "float64")
    ref = write(tmp_path / "ref", LAZY_JOB.format(output="ref.h5"))
    ok(mh.run_campaign(None, str(ref), timeout=600))
    job = write(tmp_path, LAZY_JOB.format(output="out.h5"))
    out, ckpt = tmp_path / "out.h5", tmp_path / "out.h5.ckpt"
    proc = mh.start_campaign(2, str(job), "--checkpoint-every", "0.3", log=tmp_path / "run1.log")
    t0 = time.monotonic()
    while len(list(ckpt.glob("*.npz"))) == 0 and time.monotonic() - t0 < 120:
        assert proc.poll() is None, (tmp_path / "run1.log").read_text()
        time.sleep(0.05)
    time.sleep(0.5)  # a later checkpoint: one with pending events
    mh.kill_all(proc)
    mh.wait_gone(proc)
    saved = list(ckpt.glob("*.npz"))
    assert saved, "no periodic checkpoint was written"
    with np.load(saved[0]) as z:
        assert int(z["path"]) == 1 and "lazy_S" in z.files  # a lazy state
    assert (st.read_table(out)["tasks/status"] == st.PENDING).all()
    log = ok(mh.run_campaign(2, str(job)))
    assert "(1 resumed from checkpoints)" in log, log
    assert_rows_equal(out, tmp_path / "ref" / "ref.h5")
