"""What one campaign worker holds in memory, array by array, and the kernel layout that sets part of it.
The one home of these sizes: the job's memory check (hpcepm.job.jobfile.memory_per_worker), the planner
(hpcepm.plan.memory) and the checkpoint size (hpcepm.results.sidecar.checkpoint_bytes) ask here. No numba
imported here (the job validation uses it).

N = L^D sites, item = 8 (float64) or 4 (float32), N_h = N / L (L // 2 + 1) the half-spectrum, S
snapshots, K1 grid strains, B = draw_block(N) draws per block, k = N // STEP_FRACTION the largest
avalanche step allowed for (measured: at most 128 sites at 2D L = 256, 256 at L = 512, i.e. < N / 1000),
A = avalanche_bound(N, gamma_max) avalanche records (with avalanches: true only):

    held (while a task runs)                                    bytes
      fields     s, th                                          2 item N
      sites      this step's yielding / unstable sites (int64)  8 N
      steps      the increments d (float64, grown per step)     8 min(N, max(64, 2 k))
      draws      eta block [threshold block: random_thresholds] 8 max(B, 2 k) [x 2]
      recorder   yield counts (int32), snapshot counts,         4 N (S + 1) + 16 K1 + 8 D L
                 grid curves, line counts
                 [avalanche marks (int64) and list]             [+ 8 N + PY_RECORD A]
      kernel     g and Ghat (float64 only: make_kernel's cache) 8 N + 8 N_h
                 + the layout's table                           rows: 0 (float64 reads g) / item N;
                                                                doubled rows 2 item N; planes 2 L item N
      fft        real buffer, complex half-spectrum, Ghat / N   item (N + 3 N_h)
      rows       row minima (engine, chunked FFT path)          16 N / L
      lazy       only where paths.chooses_lazy(D, L, precision) (the lazy engine path, float64; it keeps
                 every array above: its flushes are the FFT path's). b = BLOCK_SIDE[D], NB = N / b^D
                 blocks, NS = N / b segments, P = N // PERIOD_DIV, cap = max(64, min(2 P, N),
                 2 (P + k)) events (lazy_events: the capacity doubles when a step's events do not fit)
                 sf         the field at the last flush         8 N
                 events     ev_site, ev_c (3 x), ev_d (int64,   40 cap
                            int64, float64)
                 tables     TC, TW (float32)                    8 N
                 near       NC, NW (float32)                    8 b^D 27 b^(D-1)
                 blocks     S, V, keyU, keyD, smaxb, seg0;      64 NB
                            scratch failb, blb
                 segments   eb, umin, lmin, smax, su, sv, nS,   88 NS
                            nV, segblk; scratch fail, candlb
                 segoff     (int64)                             8 b^(D-1)
      small      Python objects, FFTW plan objects, counters    SMALL_BYTES

    transients (each on top of what is held then; the largest one counts)
      setup       the variant's float64 start and its temporaries, made before the FFT buffers exist:
                  (setup_per_site + setup_copy) N + setup_fixed - fft (the variant's declaration;
                  the precision's setup_copy: 8 for float32, the float64 copy that is rounded)
      checkpoint  save_state's copies (the state, below) + its largest array once more (np.savez
                  writes each array through one buffer of at most NPY_BUFFER bytes)
      lazy tables the float64 temporaries of the lazy path's tables when it starts: the larger of
                  bound_tables' LAZY_TABLE_TEMP N and near_tables' NEAR_TABLE_TEMP 8 b^D 27 b^D
                  (0 on the eager path)
      resume      the loaded state + its largest array once more (np.load reads an array whole), or
                  + the lazy tables' temporaries where larger (the lazy path starts on the loaded state)
      result      a float64 temporary 8 N + twice the snapshot counts 4 S N and the records 40 A
                  (the Result, and its pickled copy sent to rank 0)

    state (save_state: what a checkpoint holds; state_bytes)
      2 item N + 8 x (each draw block) + 4 N (S + 1) + [8 N + 40 A | 8] + 16 K1 + 8 D L + 16 L
      + STATE_SMALL (parameters, scalars, generator states, `path`)
      lazy: + 8 N (lazy_sf) + 40 NB (lazy_S, _V, _keyU, _keyD, _smaxb) + 64 NS (lazy_eb, _umin, _lmin,
      _smax, _su, _sv, _nS, _nV) + 16 P (lazy_ev_site, lazy_ev_d: the pending events, at most P at a save,
      since a step that passes P flushes); its scalars in STATE_SMALL

    worker_bytes = held + max(transients)

A worker also keeps what its caches hold of the shapes it ran before (CACHED: the lru sizes of
kernel.make_kernel, propagator's kernel tables and FFT plans): hpcepm.plan.memory adds those.

The doubled rows and the plane table are used only at the sizes where they pay (choose_layout), so at
the paper's sizes (2D L >= 256, 3D L >= 64) a float64 worker holds ~62 bytes per site and a float32
one ~36 (hpcepm 0.1: ~112). Measured with tracemalloc (numpy's arrays; tests/test_memory_sizes.py pins
held, peak and transients against a real engine): held after a run 68.7 bytes per site at 2D L = 256
float64 (arrays 68.2 + 31 KiB), 63.1 at L = 512 (62.1 + 260 KiB: the chunked FFT's plan objects); the
largest transient was the checkpoint (+36.6 / +30.2 bytes per site), the setup +24 (standard), +29
(force_balanced), +65 (force_balanced_copula, plus its 2.5 MB CDF tables), +8 more in float32. As RSS
above the ~185 MB of Python, numba and FFTW: 58.7 / 35.9 bytes per site at 2D L = 2048 (float64 /
float32; 0.1: 100.7), 69.0 / 47.7 at 3D L = 128 (0.1: 100.6). The lazy path (tracemalloc, 3D L = 48, its
default there, and 2D L = 256 with the switch moved down): held after a run 111.1 / 104.4 bytes per site
(listed: 111.8 / 104.5 without the events' room to grow), the largest transient the resume (+87 at 3D
L = 48: the tables are built on the loaded state; bound_tables alone peaks 66 bytes per site above the
float32 tables it returns, every L measured; near_tables' fixed 29.5 MiB in 2D is the 2D L = 256 peak).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from . import paths, precisions, variants

LAYOUT_ROWS, LAYOUT_ROWS2, LAYOUT_PLANES = 0, 1, 2
# The plane table holds 2 L N entries; used while it is <= PLANE_TABLE_MAX_BYTES, in 2D only for
# L < PLANE_TABLE_2D_L (measured, one-site step: table 1.5 / 2.8 / 4.6 us against rows 2.8 / 3.9 / 6.4 us
# for 2D L = 16 / 32 / 64; at L = 128 whole runs were 20% faster with rows; in 3D the table is 1.5-4x
# faster than rows for L = 16..32, but at L = 48 (85 MB, 780 bytes per site) only for one-site steps
# and slower for 8: hence the 32 MiB cap, 3D float64 L <= 32, float32 L <= 40). The doubled rows (2 N
# entries) are used while they are <= ROWS2_MAX_BYTES (2D float64 L = 128, float32 L <= 256: 10-20%
# faster there); above, the kernel itself (N entries), whose row shift is two segments: measured as fast
# or faster (2D L = 256..1024, 3D L = 48..96; 1 and 8 sites per step) with half the memory.
PLANE_TABLE_MAX_BYTES = 32 << 20
PLANE_TABLE_2D_L = 128
ROWS2_MAX_BYTES = 512 << 10
MIN_BLOCK = 4096  # random draws per block: max(N, MIN_BLOCK) up to MAX_BLOCK (grown for larger steps)
MAX_BLOCK = 1 << 16
# The largest avalanche step allowed for, as a fraction 1 / STEP_FRACTION of the sites (module docstring:
# measured < N / 1000), for the increments and the draw blocks, which grow to twice a larger step.
STEP_FRACTION = 16
# Avalanche records per site and unit of strain, at most (measured: 0.13 for L = 8..64, 0.023 at 2D L =
# 256), and the bytes of one record in the recorder's Python list (a tuple of 5 numbers; measured 173).
AVALANCHES_PER_SITE_STRAIN = 0.2
PY_RECORD = 208
# bound_tables' float64 temporaries (the two box extrema, one phase's midrange and half-range at a time)
# beyond the float32 tables it returns, per site (tracemalloc: 19.0 at 2D L = 256, 16.3 at 1024, 17.4 at
# 3D L = 64; 66 before the tables were built one source phase at a time); and
# near_tables' (a float64 value per (source phase, neighbour block, segment, site): b^D 27 b^D of them,
# whatever L), in units of that array: 2.2 in 2D (29.5 MiB), 2.7 in 3D (2.25 MiB), measured alike.
LAZY_TABLE_TEMP = 20
NEAR_TABLE_TEMP = 3
SMALL_BYTES = 1 << 20  # held beside the arrays (measured 31 KiB at 2D L = 256, 260 KiB at L = 512)
STATE_SMALL = 16 << 10  # the state's parameters (JSON), scalars and generator states
NPY_BUFFER = 16 << 20  # numpy's write buffer of np.save / np.savez (numpy.lib.format.write_array)
# The variant's start: its declaration's setup_per_site and setup_fixed (variants.py; measured with
# tracemalloc: 24.0 / 29.8 / 65.1 / 24.0 bytes per site for standard / force_balanced /
# force_balanced_copula / random_thresholds, every L, and the copula's 2.7 MB of CDF tables).
# The lru sizes of kernel.make_kernel, propagator's kernel tables and its FFT plans (pinned by a test).
CACHED = {"kernel": 16, "table": 2, "fft": 4}


@dataclass(frozen=True)
class Array:
    """One entry of the inventory: `part` as in the module docstring, `phase` 'held', 'state' or the
    transient it belongs to."""

    part: str
    name: str
    nbytes: int
    phase: str


def item_bytes(precision: str) -> int:
    """Bytes of one field value (precisions.Precision.item: 4 for float32, 8 for float64)."""
    return precisions.get(precision).item


def choose_layout(dim: int, L: int, precision: str = precisions.DEFAULT) -> int:
    """The sparse path's kernel layout for a shape (sparse.py): a speed choice only, never a bit."""
    item = item_bytes(precision)
    N = L**dim
    if 2 * L * N * item <= PLANE_TABLE_MAX_BYTES and (dim == 3 or L < PLANE_TABLE_2D_L):
        return LAYOUT_PLANES
    return LAYOUT_ROWS2 if 2 * N * item <= ROWS2_MAX_BYTES else LAYOUT_ROWS


def draw_block(N: int) -> int:
    return min(max(N, MIN_BLOCK), MAX_BLOCK)


def avalanche_bound(N: int, gamma_max: float) -> int:
    """Avalanche records of one task, at most: ceil(AVALANCHES_PER_SITE_STRAIN N gamma_max) + 16."""
    return math.ceil(AVALANCHES_PER_SITE_STRAIN * N * float(gamma_max)) + 16


def _largest_step(N: int) -> int:
    return max(1, N // STEP_FRACTION)


def _block(N: int) -> int:
    return max(draw_block(N), 2 * _largest_step(N))


def _table_bytes(dim: int, L: int, precision: str) -> int:
    item, N = item_bytes(precision), L**dim
    layout = choose_layout(dim, L, precision)
    if layout == LAYOUT_PLANES:
        return 2 * L * N * item
    if layout == LAYOUT_ROWS2:
        return 2 * N * item
    return 0 if item == 8 else N * item


def _held(dim: int, L: int, precision: str, snapshots: int, avalanches: bool, random_thresholds: bool,
          K1: int, records: int) -> list[Array]:
    item, N = item_bytes(precision), L**dim
    n_half = N // L * (L // 2 + 1)
    draws = 8 * _block(N)
    H = "held"
    out = [
        Array("fields", "s, th", 2 * item * N, H),
        Array("sites", "sites (int64)", 8 * N, H),
        Array("steps", "increments d", 8 * min(N, max(64, 2 * _largest_step(N))), H),
        Array("draws", "eta block", draws, H),
        Array("draws", "threshold block", draws if random_thresholds else 0, H),
        Array("recorder", "yield counts (int32)", 4 * N, H),
        Array("recorder", "snapshot counts (int32)", 4 * N * snapshots, H),
        Array("recorder", "grid curves, line counts", 16 * K1 + 8 * dim * L, H),
        Array("recorder", "avalanche marks (int64)", 8 * N if avalanches else 8, H),
        Array("recorder", "avalanche list", PY_RECORD * records if avalanches else 0, H),
        Array("kernel", "g, Ghat (make_kernel)", 8 * N + 8 * n_half if item == 8 else 0, H),
        Array("kernel", "layout table", _table_bytes(dim, L, precision), H),
        Array("fft", "real buffer, half-spectrum, Ghat / N", item * (N + 3 * n_half), H),
        Array("rows", "row minima", 2 * 8 * (N // L), H),
    ]
    return out + _lazy_held(dim, L, precision)


def lazy_events(dim: int, L: int) -> tuple[int, int, int]:
    """(P, the initial event capacity, its bound) of the lazy path (lazyfield.LazyField): the capacity
    starts at max(64, min(2 P, N)) and doubles (or grows to the need) when a step's events do not fit;
    the pending events are at most P + k (a step appends, then flushes past P), so the capacity stays
    below max(initial, 2 (P + k)) for the largest step k allowed for."""
    N = L**dim
    period = max(1, N // paths.PERIOD_DIV)
    cap0 = max(64, min(2 * period, N))
    return period, cap0, max(cap0, 2 * (period + _largest_step(N)))


def _lazy_sizes(dim: int, L: int) -> tuple[int, int, int, int, int]:
    """(N, NB blocks of BLOCK_SIDE^D sites, NS segments of BLOCK_SIDE sites, P, the event capacity)."""
    N, B = L**dim, paths.BLOCK_SIDE[dim]
    period, _, cap = lazy_events(dim, L)
    return N, N // B**dim, N // B, period, cap


def _lazy_held(dim: int, L: int, precision: str) -> list[Array]:
    """The lazy path's arrays beside the eager ones (which it keeps: its flushes are the FFT path's);
    none where the sample runs the eager path (paths.chooses_lazy)."""
    if not paths.chooses_lazy(dim, L, precision):
        return []
    N, NB, NS, _, cap = _lazy_sizes(dim, L)
    B = paths.BLOCK_SIDE[dim]
    H = "held"
    return [
        Array("lazy", "sf: the field at the last flush (float64)", 8 * N, H),
        Array("lazy", "events ev_site, ev_c (3 x), ev_d", 40 * cap, H),
        Array("lazy", "bound tables TC, TW (float32)", 2 * 4 * N, H),
        Array("lazy", "near tables NC, NW (float32)", 2 * 4 * B**dim * 27 * B ** (dim - 1), H),
        Array("lazy", "per block S, V, keyU, keyD, smaxb, seg0; failb, blb", 8 * 8 * NB, H),
        Array("lazy", "per segment eb, umin, lmin, smax, su, sv, nS, nV, segblk; fail, candlb", 11 * 8 * NS,
              H),
        Array("lazy", "segoff", 8 * B ** (dim - 1), H),
    ]


def _lazy_state(dim: int, L: int, precision: str) -> list[Array]:
    """The lazy_* entries of the saved state (LazyField.get_state): the per-block and per-segment arrays,
    sf and the pending events (at most P at a save: a step that passes P flushes); scalars in
    STATE_SMALL."""
    if not paths.chooses_lazy(dim, L, precision):
        return []
    N, NB, NS, period, _ = _lazy_sizes(dim, L)
    S = "state"
    return [
        Array("lazy", "lazy_sf", 8 * N, S),
        Array("lazy", "lazy_S, _V, _keyU, _keyD, _smaxb (per block)", 5 * 8 * NB, S),
        Array("lazy", "lazy_eb, _umin, _lmin, _smax, _su, _sv, _nS, _nV (per segment)", 8 * 8 * NS, S),
        Array("lazy", "lazy_ev_site, lazy_ev_d (pending events)", 16 * period, S),
    ]


def _state(dim: int, L: int, precision: str, snapshots: int, avalanches: bool, random_thresholds: bool,
           K1: int, records: int) -> list[Array]:
    item, N = item_bytes(precision), L**dim
    draws = 8 * _block(N)
    S = "state"
    return [
        Array("fields", "s", item * N, S),
        Array("fields", "th", item * N, S),
        Array("draws", "eta block", draws, S),
        Array("draws", "threshold block", draws if random_thresholds else 0, S),
        Array("recorder", "yield counts (int32)", 4 * N, S),
        Array("recorder", "snapshot counts (int32)", 4 * N * snapshots, S),
        Array("recorder", "avalanche marks (int64)", 8 * N if avalanches else 8, S),
        Array("recorder", "avalanche records", 40 * records if avalanches else 0, S),
        Array("recorder", "grid curves, line counts, line means", 16 * K1 + 8 * dim * L + 16 * L, S),
        Array("small", "parameters, scalars, generator states", STATE_SMALL, S),
    ] + _lazy_state(dim, L, precision)


def _shape_of(params: Any) -> tuple:
    """(dim, L, precision, S, avalanches, random_thresholds, K1, records, variant) of a SampleParams."""
    from . import variants

    rt = variants.get(params.variant).renews_thresholds
    K1 = int(round(float(params.gamma_max) / float(params.dgamma))) + 1
    records = avalanche_bound(int(params.N), params.gamma_max) if params.avalanches else 0
    return (int(params.dim), int(params.L), params.precision, len(params.snapshots), bool(params.avalanches),
            rt, K1, records, params.variant)


def engine_bytes(dim: int, L: int, precision: str = precisions.DEFAULT, snapshots: int = 0,
                 avalanches: bool = False, random_thresholds: bool = False) -> dict[str, int]:
    """The arrays one engine holds while it runs, by part (module docstring, 'held' without `small`; the
    grid curves of one strain, no avalanche list); 'total' is their sum."""
    parts: dict[str, int] = {}
    for a in _held(dim, L, precision, snapshots, avalanches, random_thresholds, 1, 0):
        parts[a.part] = parts.get(a.part, 0) + a.nbytes
    parts["total"] = sum(parts.values())
    return parts


def state_arrays(params: Any) -> list[Array]:
    """The arrays of the engine's saved state (save_state, a checkpoint's content) for `params`."""
    dim, L, precision, S, aval, rt, K1, records, _ = _shape_of(params)
    return _state(dim, L, precision, S, aval, rt, K1, records)


def worker_arrays(params: Any) -> list[Array]:
    """Every entry of the module docstring for one task of `params` (a SampleParams): held, the state and
    each transient."""
    dim, L, precision, S, aval, rt, K1, records, variant = _shape_of(params)
    held = _held(dim, L, precision, S, aval, rt, K1, records)
    held.append(Array("small", "Python objects, FFTW plans, counters", SMALL_BYTES, "held"))
    state = _state(dim, L, precision, S, aval, rt, K1, records)
    state_total = sum(a.nbytes for a in state)
    largest = max(a.nbytes for a in state)
    N = L**dim
    fft = sum(a.nbytes for a in held if a.part == "fft")
    v = variants.get(variant)
    setup = (v.setup_per_site + precisions.get(precision).setup_copy) * N + v.setup_fixed
    result = 8 * N + 2 * (4 * S * N + (40 * records if aval else 0))
    tables = 0
    if paths.chooses_lazy(dim, L, precision):  # bound_tables, then near_tables (which holds no L-sized array)
        b = paths.BLOCK_SIDE[dim]
        tables = max(LAZY_TABLE_TEMP * N, NEAR_TABLE_TEMP * 8 * b**dim * 27 * b**dim)
    return held + state + [
        Array("setup", "the variant's start and temporaries (before the FFT buffers)", max(0, setup - fft),
              "setup"),
        Array("lazy tables", "bound_tables' or near_tables' float64 temporaries (the lazy path's start)",
              tables, "lazy tables"),
        Array("checkpoint", "save_state copies + one write buffer", state_total + min(largest, NPY_BUFFER),
              "checkpoint"),
        Array("resume", "the loaded state + one read buffer, or the lazy tables' temporaries",
              state_total + max(largest, tables), "resume"),
        Array("result", "float64 temporary, Result and its pickled copy", result, "result"),
    ]


def held_bytes(arrays: list[Array]) -> int:
    return sum(a.nbytes for a in arrays if a.phase == "held")


def transients(arrays: list[Array]) -> dict[str, int]:
    """Bytes of each transient phase of an inventory."""
    out: dict[str, int] = {}
    for a in arrays:
        if a.phase not in ("held", "state"):
            out[a.phase] = out.get(a.phase, 0) + a.nbytes
    return out


def worker_bytes(params: Any) -> int:
    """Peak bytes one worker's arrays reach on a task of `params`: held + the largest transient (above
    the libraries' baseline, without what its caches keep of earlier shapes)."""
    arrays = worker_arrays(params)
    return held_bytes(arrays) + max(transients(arrays).values())
