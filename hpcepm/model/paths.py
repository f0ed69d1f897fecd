"""Which engine path a sample runs, and what makes the lazy path's bits: the one home of both (no numba
here: the job's validation and its model hash ask, hpcepm.job.jobfile).

    eager   every step touches every site (sparse kernel adds for k <= k_star, an FFT above)
    lazy    a step touches only the rows whose stability it can change (hpcepm.model.lazy, docs/MODEL.md)

The lazy path gives the same dynamics (the same triggers, unstable sets and counters, Delta n_max and
its strain; the curves to round-off) but not the same bits: its flushes add many steps' events in one
FFT. So it is chosen by the lattice alone (chooses_lazy: a pure function of dim, L and the precision,
like k_star), and its identity (identity(): the revision and every constant that moves a bit) joins the
model part of a job whose ensembles run it (jobfile.Job.model), so that a result file never mixes the
two paths without saying so. A job whose lattices all stay eager keeps its model hash.
"""

from __future__ import annotations

from typing import Any

from . import precisions

EAGER, LAZY = "eager", "lazy"
PATHS = (EAGER, LAZY)
# From these sizes on the lazy path is the default (the measured switch: benchmarks/lazy_engine.py).
LAZY_MIN_L = {2: 1024, 3: 48}
BLOCK_SIDE = {2: 16, 3: 4}  # bounds per block of BLOCK_SIDE^D sites, syncs per row of BLOCK_SIDE sites
# A flush at the latest every N / PERIOD_DIV events.
PERIOD_DIV = 512
# Cost weights, in units of one site add of a sync: a flush (one FFT of the pending events, then every
# block exact) per site, a bound update per block and event. The path flushes when the syncs since the
# last flush have cost one flush, or when a step's bound updates would.
FLUSH_COST = 10.0
BOUND_COST = 0.5
REVISION = 1  # of the path's decisions and bits


def lazy_refusal(dim: int, L: int, precision: str, block: int | None = None) -> str:
    """Why the lazy path cannot run an L^dim lattice in `precision` with blocks of side `block` (default
    BLOCK_SIDE) ('' when it can)."""
    if not precisions.get(precision).exact:
        return "the lazy path is float64 only (its float32 slack after 1000 pending events would be ~3e-3)"
    B = BLOCK_SIDE[dim] if block is None else block
    if L % B or L < 3 * B:
        return f"L = {L} is not a multiple of the block side {B} with at least 3 blocks per axis"
    return ""


def chooses_lazy(dim: int, L: int, precision: str) -> bool:
    """The engine's default path: lazy from LAZY_MIN_L on, where it can run."""
    return L >= LAZY_MIN_L[dim] and not lazy_refusal(dim, L, precision)


def default_path(dim: int, L: int, precision: str) -> str:
    return LAZY if chooses_lazy(dim, L, precision) else EAGER


def identity() -> dict[str, Any]:
    """What makes the lazy path's bits (its decisions and its sums): joins a job's model part."""
    return {"revision": REVISION, "block_side": {str(d): b for d, b in BLOCK_SIDE.items()},
            "period_div": PERIOD_DIV, "flush_cost": FLUSH_COST, "bound_cost": BOUND_COST}
