"""The AQS loop of one sample (docs/MODEL.md, docs/INTERFACES.md): no MPI, no HDF5.

State: the offset-free stress field s and the strain gamma, with sigma_j = s_j + gamma (mu = 1): the
uniform elastic load of a trigger is one scalar add instead of a pass over the lattice.

    trigger:    margin_j = th_j - (s_j + gamma),  i* = argmin margin (first flat index on ties),
                gamma <- gamma + margin_i*;  site i* yields with d = eta (forced: no float comparison)
    avalanche:  U = {j : |s_j + gamma| > th_j} (increasing flat index),
                d_j = sign(sigma_j) (|sigma_j| - th_j + eta_j) for j in U, all at once
    each step:  s <- s + G * d   (Propagator: sparse kernel adds for k <= k_star, FFT above)
    random_thresholds: every yielding site then draws th = 1 + 0.1 z (z with th <= 0 skipped), after its
                d was computed with the old threshold.

Stop rule (stops.py): with params.stop = 'dn_final' the loop ends, before the next trigger, as soon as the
last AQS step left 1 - n <= Delta n_max (the rule's StopRule.ends on the recorder's integer counts); the grid
points below that next trigger are recorded, the later ones stay NaN. Nothing else changes: every step
before is the same, so Delta n_max and its strain are bitwise those of a run to gamma_max.

An initially unstable state is first relaxed as an avalanche at strain 0 (no trigger): the preparation,
recorded apart (observables.py), after which the recorder forgets which sites have yielded, so n and the
dn_final rule count the yields of AQS steps only. An avalanche still unstable after params.step_limit
steps raises RuntimeError.

Random numbers (INTERFACES.md): three PCG64 streams from the task seed, k = 0 initial state, 1 eta,
2 thresholds; eta and z drawn from blocks (at most MAX_BLOCK draws, grown for a larger step), consumed
in the convention order (trigger, then each step's sites in increasing flat index), which gives the
same sequence as one-at-a-time draws whatever the block size. The blocks and their read positions are
part of the saved state, so a restart is bitwise exact.

Precision and threads (SampleParams): s and th are arrays of the precision's type (float32: rounded
from the drawn float64 initial state); the strain, the increments d, their sums and every observable
are float64. The next trigger comes from the row minima of the margin that every step's scan leaves
(Propagator.trigger_after_scan), recomputed from scratch only after a restart. threads sets numba's
thread count for the parallel sparse steps and the FFT path's pool (propagator.py): it never changes
a bit, so it is not part of the saved state's parameters.

Speed: the sparse steps of an avalanche run inside one numba function (avalanche._sparse_steps); FFT
steps, draw refills and the threshold skip rule go through the Python step (_python_step), which does
the same operations in the same order (a test checks the two give the same bits). The draw blocks are
streams.DrawBuffer, the saved state's checks savedstate.py. The arrays cross into numba as records
(records.py: the propagator's SparseContext, the recorder's YieldArrays, the Draws), its report comes
back as an avalanche.SparseSteps.

Counters (Result.counters, sample.COUNTERS): the engine counts its own operations, on both step paths:

    steps = fft_steps + sparse_steps,   events = sparse_events + (events of the FFT steps)

sparse_events is -1 (unknown) for good in a run resumed from a state saved before it was counted
(STATE_VERSION < 3): its events before the save are not known.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from . import precisions, stops, variants
from .avalanche import _DONE, AvalancheAt, Draws, SparseSteps, _sparse_steps, avalanche_increments
from .lazyfield import LazyField
from .memory import draw_block
from .observables import Recorder, field_mean, invariant_line_means
from .paths import EAGER, LAZY, PATHS, default_path, lazy_refusal
from .propagator import Propagator
from .records import wire
from .sample import COUNTERS, Result, SampleParams
from .savedstate import block_state as _block_state
from .savedstate import exact as _exact
from .savedstate import model_params as _model_params
from .savedstate import params_bytes as _params_bytes
from .streams import NEW_THRESHOLD_MEAN, NEW_THRESHOLD_STD, DrawBuffer, task_streams
from .streams import bitgen_get as _bitgen_get
from .streams import bitgen_set as _bitgen_set
from .workers import use_threads

# 2: precision; params without threads; draw blocks of any size. 3: the sparse_events counter (an older
# state resumes with it -1, unknown: observables.Recorder.set_state). Reads 1 and 2 as well.
STATE_VERSION = 3
READS_STATE_VERSIONS = (1, 2, 3)
POLL_S = 0.2  # should_stop is polled at most this often


def choose_path(params: SampleParams, path: str | None = None) -> str:
    """The engine path of a sample: `path` when given ('eager' or 'lazy', ValueError if the lazy path
    cannot run it), else paths.default_path (a pure function of dim, L and the precision)."""
    if path is None:
        return default_path(params.dim, params.L, params.precision)
    if path not in PATHS:
        raise ValueError(f"path must be {EAGER!r} or {LAZY!r}, got {path!r}")
    if path == LAZY and not precisions.get(params.precision).exact:  # the block side is LazyField's
        raise ValueError(f"path 'lazy': {lazy_refusal(params.dim, params.L, params.precision)}")
    return path


class Simulation:
    """One AQS sample, advanced in pieces; see INTERFACES.md for the contract.

    Simulation(params, seed, state=None, switch=None):
      state: (sigma, thresholds) arrays of shape (L,)*D that replace the drawn initial state (test cases);
      switch: overrides the propagator's k_star (tests force the sparse or the FFT path); it is saved
      with the state and reported as Result.fft_switch.
    gamma: the strain up to which the run is complete (every trigger at a strain <= gamma is done).
    done, rec (the observables.Recorder), prop (the Propagator), s and th (flat offset-free stresses,
    sigma = s + strain of the last trigger, and thresholds), fast (False: every step in Python, for tests).
    After a RuntimeError (runaway avalanche) the object is unusable.
    """

    def __init__(self, params: SampleParams, seed: np.random.SeedSequence | int,
                 state: tuple[np.ndarray, np.ndarray] | None = None, switch: int | None = None,
                 path: str | None = None, lazy_options: dict | None = None) -> None:
        self._setup(params, switch, path)
        rng_init, rng_eta, rng_th = task_streams(seed)
        self._eta = DrawBuffer(rng_eta, "exponential", self._block)
        self._z = DrawBuffer(rng_th, "normal", self._block if self._random_th else 0)
        if state is None:
            from .initial import initial_state

            sigma, th = initial_state(params, rng_init)
        else:
            sigma, th = state
        shape = (params.L,) * params.dim
        for name, a in (("sigma", sigma), ("thresholds", th)):
            if np.shape(a) != shape:
                raise ValueError(f"initial {name} must have shape {shape}, got {np.shape(a)}")
        dtype = self.prop.dtype
        self.s = np.array(sigma, dtype=np.float64).reshape(-1).astype(dtype, copy=False)
        self.th = np.array(th, dtype=np.float64).reshape(-1).astype(dtype, copy=False)
        if not np.all(np.isfinite(self.s)):
            raise ValueError("initial sigma must be finite")
        if not np.all(self.th > 0) or not np.all(np.isfinite(self.th)):
            raise ValueError("initial thresholds must be finite and > 0")
        self._gload = 0.0  # strain of the last trigger: the uniform load offset of s
        self._reached = 0.0
        self._relaxed = False
        self._dsum = 0.0  # sum of every plastic increment so far
        self._mean0 = field_mean(self.s)
        self._lines0 = invariant_line_means(self.s, params.dim, params.L)
        self._uniform_thresholds()
        self._start_lazy(lazy_options)
        self._wall = 0.0
        self._cpu = 0.0
        self.done = False
        self._gamma_stop = math.nan

    def _setup(self, params: SampleParams, switch: int | None, path: str | None = None) -> None:
        if not isinstance(params, SampleParams):
            raise ValueError(f"params must be a SampleParams, got {type(params).__name__}")
        self.params = params
        self.path = choose_path(params, path)
        self._lazy: LazyField | None = None
        self.prop = Propagator((params.dim, params.L), params.threads, switch, precision=params.precision)
        N = params.N
        self._N = N
        self._block = draw_block(N)
        self._random_th = variants.get(params.variant).renews_thresholds
        self._rule = stops.get(params.stop)
        self._ends = self._rule.ends  # the rule's own test (stops.StopRule.ends); None: to gamma_max
        self.rec = Recorder(params)
        self._sites = np.zeros(N, dtype=np.int64)  # this step's yielding sites, then the scan's output
        self._d = np.zeros(min(N, max(self.prop.k_star, 64)))  # increments; grown for larger steps
        self._rmin_ok = False  # prop.rmin describes the current state (set by every completed scan)
        self._limit = params.step_limit
        self._ctx_w = wire(self.prop.sparse_context())  # records.py: what _sparse_steps is handed
        self._draws_w: tuple = ()
        self.fast = True  # False: every step in _python_step (tests check both give the same bits)
        self.fft_s = 0.0  # wall time in FFT steps since this object was made (benchmarks; not saved)

    def _uniform_thresholds(self) -> None:
        """Tell the propagator when every threshold is the same value for good (all variants but
        random_thresholds, whose thresholds are redrawn): its adds then skip reading th. Same bits."""
        th = self.th
        same = not self._random_th and th.size > 0 and bool(np.all(th == th[0]))
        self.prop.uniform_threshold = float(th[0]) if same else 0.0
        self._ctx_w = wire(self.prop.sparse_context())

    def _start_lazy(self, options: dict | None) -> None:
        """The lazy path's state (lazyfield.py) on the current s, th; options: LazyField's keywords
        (tests and benchmarks: period, block, debug, bound_scale)."""
        if self.path == LAZY:
            self._lazy = LazyField(self.prop, self.s, self.th, self._random_th, **(options or {}))
        elif options:
            raise ValueError("lazy_options need path='lazy'")

    @property
    def gamma(self) -> float:
        return self._reached

    @property
    def lazy(self) -> LazyField | None:
        """The lazy path's state (None on the eager path): its stats count flushes and syncs."""
        return self._lazy

    # ---- one avalanche -----------------------------------------------------------------------------------
    def _renew_thresholds(self, k: int) -> None:
        z = self._z
        z.ensure(k)
        new = NEW_THRESHOLD_MEAN + NEW_THRESHOLD_STD * z.buf[z.pos:z.pos + k]
        if np.all(new > 0.0):
            self.th[self._sites[:k]] = new
            z.pos += k
            return
        for m in range(k):  # a z with th <= 0 (|z| >= 10) is skipped: one at a time here, never in practice
            while True:
                t = NEW_THRESHOLD_MEAN + NEW_THRESHOLD_STD * z.take()
                if t > 0.0:
                    break
            self.th[self._sites[m]] = t

    def _python_step(self, k: int, trigger_first: bool) -> tuple[int, float]:
        """One avalanche step of sites[:k] in Python (FFT steps, refills, the threshold skip rule):
        increments (the trigger's is eta), new thresholds, yield counts, sigma += G * d with the scan.
        Returns (nu, sum of this step's increments)."""
        if k > self._d.size:
            self._d = np.zeros(min(self._N, max(k, 2 * self._d.size)))
        s, th, sites, d, eta = self.s, self.th, self._sites, self._d, self._eta
        gamma = self._gload
        eta.ensure(k)
        if trigger_first:
            x = float(eta.buf[eta.pos])
            d[0] = x
        else:
            x = avalanche_increments(s, th, gamma, sites, k, eta.buf, eta.pos, d)
        eta.pos += k
        if self._random_th:
            self._renew_thresholds(k)
        self._distinct += self.rec.yields(sites, k)
        fft = k > self.prop.k_star  # the lazy path counts its steps as the eager one would
        if fft:
            self.rec.counters["fft_steps"] += 1
        else:
            self._count_sparse(1, k)
        if self._lazy is not None:
            return self._lazy.step(sites, d, k, th, gamma, sites), x
        if fft:
            t0 = time.perf_counter()
            nu = self.prop.apply_fft(s, sites, d, k, th, gamma, sites)
            self.fft_s += time.perf_counter() - t0
            return nu, x
        return self.prop.apply_sparse(s, sites, d, k, th, gamma, sites), x

    def _count_sparse(self, steps: int, events: int) -> None:
        """Add sparse steps and their events to the counters (sparse_events stays -1 once unknown)."""
        cnt = self.rec.counters
        cnt["sparse_steps"] += steps
        if cnt["sparse_events"] >= 0:
            cnt["sparse_events"] += events

    def _draws_wire(self) -> tuple:
        """records.wire of the current draw blocks (a refill may have replaced a block's array)."""
        w, eta, z = self._draws_w, self._eta.buf, self._z.buf
        if not w or w[0] is not eta or w[1] is not z:
            w = self._draws_w = wire(Draws(eta=eta, z=z, random_th=bool(self._random_th)))
        return w

    def _avalanche(self, trigger: int | None, k: int) -> None:
        """The trigger site (if any), then every unstable site at once until all are stable.
        Without a trigger, self._sites[:k] are the unstable sites of the current state. Sparse steps run
        in _sparse_steps (numba), the others in _python_step: the same operations in the same order."""
        self._rmin_ok = False
        if k == 0:
            self._rmin_ok = True  # k came from a scan of this state
            return
        rec, cnt, eta, z = self.rec, self.rec.counters, self._eta, self._z
        gamma = self._gload
        nmax0 = rec.begin_avalanche()
        first = trigger is not None
        if first:
            self._sites[0] = trigger
        steps = events = 0
        self._distinct = 0
        dsum = 0.0
        while True:
            if self.fast and self._lazy is None:
                at = AvalancheAt(rec.aval_id, k, first, eta.pos, z.pos, rec.nmax, steps, dsum,
                                 self.prop.k_star, self._limit)
                r = SparseSteps._make(_sparse_steps(self.s, self.th, gamma, self._sites, self._d, self._ctx_w,
                                                    self._draws_wire(), rec.yields_wire, wire(at)))
                k, eta.pos, z.pos, rec.nmax, steps, dsum = r.k, r.eta_pos, r.z_pos, r.nmax, r.steps, r.dsum
                events += r.events
                self._distinct += r.distinct
                self._count_sparse(r.sparse_steps, r.events)
                first = first and r.events == 0
                if r.status == _DONE:
                    break
            if steps >= self._limit:
                raise RuntimeError(
                    f"runaway avalanche: still {k} unstable sites after {steps} steps at gamma={gamma!r} "
                    f"(params.max_avalanche_steps, step_limit={self._limit})")
            nu, x = self._python_step(k, first)
            first = False
            dsum += x
            events += k
            steps += 1
            if nu == 0:
                break
            k = nu
        self._dsum += dsum
        cnt["steps"] += steps
        cnt["events"] += events
        rec.end_avalanche(gamma, events, self._distinct, dsum, nmax0, initial=trigger is None)
        self._rmin_ok = True  # the last step's scan saw the final state

    # ---- driving -----------------------------------------------------------------------------------------
    def advance(self, gamma: float | None = None, should_stop: Callable[[], bool] | None = None) -> bool:
        """Run until every grid point <= gamma (default gamma_max) is recorded; False if should_stop said so
        (polled between AQS steps, at most every POLL_S seconds)."""
        p = self.params
        if gamma is not None and (isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.number))
                                  or math.isnan(gamma)):
            raise ValueError(f"gamma must be a number (the strain to advance to), got {gamma!r}")
        target = p.gamma_max if gamma is None else min(float(gamma), p.gamma_max)
        t0, c0 = time.perf_counter(), time.process_time()
        last_poll = t0
        rec, prop = self.rec, self.prop
        if prop.parallel:
            use_threads(prop.threads)
        try:
            if not self._relaxed:
                self._avalanche(None, prop.scan(self.s, self.th, 0.0, self._sites))
                self._relaxed = True
            while not self.done:
                i, x = self._next_trigger()
                g_next = self._gload + x
                rec.record_before(g_next, self.s, self._mean_of)
                if g_next > p.gamma_max:
                    rec.record_before(math.inf, self.s, self._mean_of)
                    self.done = True
                    self._reached = p.gamma_max
                    self._gamma_stop = p.gamma_max
                    break
                if self._ends is not None and self._ends(rec.jmax, rec.nmax, rec.per_line):
                    self.done = True  # Delta n_max is final: no later step can exceed it
                    self._gamma_stop = self._gload
                    self._reached = max(self._reached, self._gload)
                    break
                if g_next > target:
                    break
                if should_stop is not None:
                    now = time.perf_counter()
                    if now - last_poll >= POLL_S:
                        last_poll = now
                        if should_stop():
                            self._reached = max(self._reached, self._gload)
                            return False
                self._gload = g_next
                rec.counters["triggers"] += 1
                self._avalanche(i, 1)
            self._reached = max(self._reached, target)
            return True
        finally:
            self._wall += time.perf_counter() - t0
            self._cpu += time.process_time() - c0

    def _next_trigger(self) -> tuple[int, float]:
        """(i*, margin): from the last scan's row minima when they describe this state (bitwise the same
        as a fresh pass, which runs after a restart); on the lazy path from its blocks (lazyfield.py)."""
        if self._lazy is not None:
            return self._lazy.next_trigger(self.th, self._gload)
        if self._rmin_ok:
            return self.prop.trigger_after_scan(self.s, self.th, self._gload)
        self._rmin_ok = True
        return self.prop.next_trigger(self.s, self.th, self._gload)

    @property
    def _mean_of(self) -> Callable[[], float] | None:
        """How the recorder gets mean(s) (None: from s itself; lazy: without syncing the field)."""
        return None if self._lazy is None else self._lazy.mean

    # ---- results -----------------------------------------------------------------------------------------
    @property
    def fft_switch(self) -> int:
        return self.prop.k_star

    def residuals(self) -> tuple[float, float]:
        """(residual_mean_stress, residual_line_means) of the current state (observables.py)."""
        r_mean = abs(field_mean(self.s) - (self._mean0 - self._dsum / self._N))
        drift = invariant_line_means(self.s, self.params.dim, self.params.L) - self._lines0
        return r_mean, float(drift.max() - drift.min())

    def result(self) -> Result:
        """The finished run's Result; `extra` holds the declared extra outputs (model/outputs.py)."""
        from .outputs import compute_extras

        if not self.done:
            raise RuntimeError("result() needs a finished run: call advance() until done")
        if self._lazy is not None:  # s exact everywhere (residuals, extras): the run is over
            self._lazy.flush(None, self._gload, None)
        p, rec = self.params, self.rec
        r_mean, r_lines = self.residuals()
        shape = (p.L,) * p.dim
        return Result(
            gamma=p.grid,
            sigma=rec.sig_grid.copy(),
            n=rec.n_grid.copy(),
            dsig_max=rec.dsig_max,
            gamma_at_dsig_max=rec.gamma_at_dsig_max,
            dn_max=rec.dn_max,
            gamma_at_dn_max=rec.gamma_at_dn_max,
            dn_initial=rec.dn_initial,
            dsig_initial=rec.dsig_initial,
            counters=dict(rec.counters),
            wall_s=self._wall,
            cpu_s=self._cpu,
            residual_mean_stress=r_mean,
            residual_line_means=r_lines,
            fft_switch=self.prop.k_star,
            snapshot_gamma=rec.snap_gamma.copy(),
            snapshot_counts=rec.snap_counts.reshape((-1,) + shape).copy() if p.snapshots else None,
            avalanches=rec.avalanche_array() if p.avalanches else None,
            extra=compute_extras(self),
            stop=self._rule.code,
            gamma_stop=self._gamma_stop,
        )

    # ---- saved state -------------------------------------------------------------------------------------
    def save_state(self) -> dict[str, np.ndarray]:
        """Flat {name: array} (scalars as 0-d arrays), storable as .npz or an HDF5 group; with from_state the
        continuation is bitwise identical to an uninterrupted run (wall/cpu times aside)."""
        st = {
            "state_version": np.array(STATE_VERSION),
            "params_json": _params_bytes(self.params),
            "s": self.s.copy(),
            "th": self.th.copy(),
            "gload": np.array(self._gload),
            "reached": np.array(self._reached),
            "relaxed": np.array(self._relaxed),
            "done": np.array(self.done),
            "gamma_stop": np.array(self._gamma_stop),
            "dsum": np.array(self._dsum),
            "mean0": np.array(self._mean0),
            "lines0": self._lines0.copy(),
            "wall_s": np.array(self._wall),
            "cpu_s": np.array(self._cpu),
            "fft_switch": np.array(self.prop.k_star),
            "eta_buf": self._eta.buf.copy(),
            "eta_pos": np.array(self._eta.pos),
            "eta_rng": _bitgen_get(self._eta.rng),
            "z_buf": self._z.buf.copy(),
            "z_pos": np.array(self._z.pos),
            "z_rng": _bitgen_get(self._z.rng),
            "path": np.array(PATHS.index(self.path)),
        }
        if self._lazy is not None:
            st.update(self._lazy.get_state())
        st.update(self.rec.get_state())
        return st

    @classmethod
    def from_state(cls, params: SampleParams, state: dict[str, np.ndarray]) -> Simulation:
        """Rebuild a Simulation saved by save_state() for the same params (ValueError otherwise)."""
        if not isinstance(params, SampleParams):
            raise ValueError(f"params must be a SampleParams, got {type(params).__name__}")
        try:
            version = int(np.asarray(state["state_version"]))
            saved = bytes(np.asarray(state["params_json"], dtype=np.uint8))
        except KeyError as e:
            raise ValueError(f"state lacks entry {e.args[0]!r}: not an engine state") from None
        if version not in READS_STATE_VERSIONS:
            raise ValueError(f"state_version {version} is not supported (expected one of "
                             f"{', '.join(map(str, READS_STATE_VERSIONS))})")
        if _model_params(saved) != _model_params(bytes(_params_bytes(params))):
            raise ValueError(f"state was saved for other parameters: {saved.decode()} != "
                             f"{bytes(_params_bytes(params)).decode()}")
        self = cls.__new__(cls)
        try:
            path = PATHS[int(np.asarray(state["path"]))] if "path" in state else EAGER
            self._setup(params, int(np.asarray(state["fft_switch"])), path)
            N = params.N
            self.s = _exact(state, "s", (N,), self.prop.dtype)
            self.th = _exact(state, "th", (N,), self.prop.dtype)
            self._uniform_thresholds()
            self._gload = float(np.asarray(state["gload"]))
            self._reached = float(np.asarray(state["reached"]))
            self._relaxed = bool(np.asarray(state["relaxed"]))
            self.done = bool(np.asarray(state["done"]))
            self._gamma_stop = float(np.asarray(state.get("gamma_stop", math.nan)))
            self._dsum = float(np.asarray(state["dsum"]))
            self._mean0 = float(np.asarray(state["mean0"]))
            self._lines0 = _exact(state, "lines0", (2 * params.L,), np.float64)
            self._wall = float(np.asarray(state["wall_s"]))
            self._cpu = float(np.asarray(state["cpu_s"]))
            _, rng_eta, rng_th = task_streams(0)  # placeholders, their states are overwritten below
            self._eta = DrawBuffer(rng_eta, "exponential", self._block)
            self._eta.buf, self._eta.pos = _block_state(state, "eta")
            _bitgen_set(rng_eta, state["eta_rng"])
            self._z = DrawBuffer(rng_th, "normal", 0)
            self._z.buf, self._z.pos = _block_state(state, "z")
            _bitgen_set(rng_th, state["z_rng"])
            self.rec.set_state(state)
            if self.path == LAZY:
                self._start_lazy({"block": int(np.asarray(state["lazy_B"])),
                                  "period": int(np.asarray(state["lazy_period"]))})
                self._lazy.set_state(state)
        except KeyError as e:
            raise ValueError(f"state lacks entry {e.args[0]!r}") from None
        return self


def run(params: SampleParams, seed: np.random.SeedSequence | int) -> Result:
    """One sample to gamma_max: Simulation(params, seed).advance(); .result()."""
    sim = Simulation(params, seed)
    sim.advance()
    return sim.result()


def warm_up() -> None:
    """Load numba's compiled code once per process (both paths, both dimensions, every variant), so that a
    task's measured wall_s / cpu_s is its own work and not the process's start-up. Results are unaffected."""
    for precision in precisions.NAMES:
        for dim in (2, 3):
            # one variant per numba path: the loops differ only in whether a yield renews its threshold
            for v in {v.renews_thresholds: v for v in reversed(variants.DECLARED)}.values():
                p = SampleParams(dim=dim, L=4, R=0.3, variant=v.name, M=0.9 if v.uses_M else None,
                                 gamma_max=0.5, dgamma=0.5, precision=precision)
                for switch in (0, p.N):
                    Simulation(p, 0, switch=switch).advance()
                if precisions.get(precision).exact:  # the lazy path is float64 only
                    p6 = SampleParams(dim=dim, L=6, R=0.3, variant=v.name, M=0.9 if v.uses_M else None,
                                      gamma_max=0.5, dgamma=0.5)
                    Simulation(p6, 0, path="lazy", lazy_options={"block": 2}).advance()


__all__ = ["COUNTERS", "DrawBuffer", "Simulation", "run", "task_streams", "warm_up"]
