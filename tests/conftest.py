"""Test-wide hooks: tests marked `mpi` (they launch real `mpirun`) are skipped where it is not installed;
every other test runs, including the campaign tests that use one plain process. After each test, what is
left of its runs through tests/fault_inject.py is killed (mpi_helpers.kill_injected)."""

from __future__ import annotations

import shutil

import mpi_helpers
import pytest


def pytest_collection_modifyitems(config, items):
    if shutil.which("mpirun") is not None:
        return
    skip = pytest.mark.skip(reason="mpirun not installed")
    for item in items:
        if "mpi" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _no_stopped_runs_left():
    yield
    mpi_helpers.kill_injected()
