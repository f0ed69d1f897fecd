"""Compiling the engine's numba kernels into the on-disk cache, and saying so.

numba compiles every kernel (2D and 3D, float64 and float32, sparse and FFT paths, every variant) the
first time a process of a new hpcepm version runs one: about a minute on a 2-core machine, during which a
campaign shows no progress. `make install` ends with `python -m hpcepm.model.warmup`, so that minute is
paid there; a campaign or hpcepm-run that still finds the cache cold (another NUMBA_CACHE_DIR, a new
machine) says why it is silent. The cache folder and its stamp are hpcepm/_numba.py's.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable

from .._numba import kernels_compiled, mark_compiled

COLD = "compiling kernels (first run after install or upgrade: about a minute, once per version)"


def compile_kernels(log: Callable[[str], None] | None = None) -> float | None:
    """Load the compiled kernels (engine.warm_up), compiling them first if this model version's cache is
    cold; then stamp the cache. Returns the seconds spent compiling, None when the cache was warm. `log`
    gets COLD before a compile and the time after it."""
    from .engine import warm_up

    if kernels_compiled():
        warm_up()
        return None
    if log:
        log(COLD)
    t0 = time.perf_counter()
    warm_up()
    mark_compiled()
    dt = time.perf_counter() - t0
    if log:
        log(f"kernels compiled in {dt:.1f} s (cache {os.environ.get('NUMBA_CACHE_DIR', '?')})")
    return dt


def main() -> int:
    """python -m hpcepm.model.warmup: what `make install` runs last."""
    if compile_kernels(log=lambda m: print(f"[install] {m}", flush=True)) is None:
        print(f"[install] kernels already compiled (cache {os.environ.get('NUMBA_CACHE_DIR', '?')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
