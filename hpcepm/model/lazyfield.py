"""The lazy path's state and its three operations for the engine (the loops and the invariant: lazy.py).

    LazyField(prop, s, th, random_th, period=None, block=None, debug=False)
    step(sites, d, k, th, gamma, unstable) -> nu    s += G * d (deferred), the next unstable set in flat order
    next_trigger(th, gamma) -> (i, margin)          the eager definition, from the blocks that can hold it
    mean() -> float                                 mean of the exact field (last flush's - sum d / N)
    flush(th, gamma, ...)                           every block exact (also at the end of a run)

`s` is the engine's own array: block b of it is the field after events 0 .. eb_b - 1 (exact for the
synced blocks, in particular for every site a step yields). The state (get_state / set_state) is part of
the engine's saved state, so a resume continues bitwise.

debug=True keeps an eager copy of the field (the sparse path's adds on every event) and checks after
every step and trigger that the unstable set and the trigger are the eager copy's, and that every
deferred site has moved by no more than its block's bounds (LazyBoundViolation otherwise); tests use it.
"""

from __future__ import annotations

import numpy as np

from . import lazy, paths
from .kernel import make_kernel
from .observables import field_mean
from .records import wire


class LazyBoundViolation(AssertionError):
    """The debug mode found a deferred site outside its block's certified bounds, or a step or trigger
    that differs from the eager copy's."""


class LazyField:
    _BLOCK = ("S", "V", "keyU", "keyD", "smaxb")
    _SEGMENT = ("eb", "umin", "lmin", "smax", "su", "sv", "nS", "nV")
    _SCALARS = ("E", "Ef", "thmax", "mean_f", "pend_dsum", "pend_abs", "work")

    def __init__(self, prop, s: np.ndarray, th: np.ndarray, random_th: bool, period: int | None = None,
                 block: int | None = None, debug: bool = False, bound_scale: float = 1.0) -> None:
        dim, L = prop.dim, prop.L
        why = paths.lazy_refusal(dim, L, prop.precision, block)
        if why:
            raise ValueError(f"lazy path: {why}")
        self.prop = prop
        self.s = s
        self.N = N = prop.N
        self.B = block if block is not None else paths.BLOCK_SIDE[dim]
        self.geo = lazy.geometry(dim, L, self.B)
        self.NB = N // (self.B ** dim)
        self.NS = N // self.B
        self.period = period if period is not None else max(1, N // paths.PERIOD_DIV)
        self.random_th = bool(random_th)
        self.g = make_kernel(dim, L).g.reshape(-1)
        tc, tw = lazy.bound_tables(self.g, self.geo)
        nc, nw = lazy.near_tables(self.g, self.geo)
        if bound_scale != 1.0:  # tests plant a wrong bound with it
            tw, nw = tw * np.float32(bound_scale), nw * np.float32(bound_scale)
        self.sf = s.copy()
        cap = max(64, min(2 * self.period, N))  # grown when a step needs more (_grow)
        z = {"ev_site": np.zeros(cap, dtype=np.int64), "ev_c": np.zeros((3, cap), dtype=np.int64),
             "ev_d": np.zeros(cap), "TC": tc, "TW": tw, "NC": nc, "NW": nw}
        z.update({a: np.zeros(self.NB) for a in self._BLOCK})
        z.update({a: np.zeros(self.NS) for a in self._SEGMENT})
        z["eb"] = np.zeros(self.NS, dtype=np.int64)
        z["seg0"], z["segoff"], z["segblk"] = lazy.segment_maps(self.geo)
        self.z = lazy.LazyArrays(**z)
        self._z_w = wire(self.z)
        self.fail = np.zeros(self.NS, dtype=np.int64)
        self.failb = np.zeros(self.NB, dtype=np.int64)
        self.candlb = np.zeros(self.NS)
        self.blb = np.zeros(self.NB)
        self.E = 0
        self.Ef = 0
        self.thmax = float(th.max())
        self.mean_f = field_mean(s)
        self.pend_dsum = 0.0
        self.pend_abs = 0.0  # sum |d| of the pending events (the slack's bound on |S|)
        self.work = 0  # site adds of the syncs since the last flush (the flush rule)
        self.stats = dict.fromkeys(("steps", "flushes", "synced", "sync_events", "trigger_synced",
                                    "trigger_sync_events", "trigger_candidates", "triggers"), 0)
        self.debug = bool(debug)
        self.eager = s.copy() if debug else None
        self._tu = prop.uniform_threshold
        lazy.all_stats(s, th, self._tu, self.geo, self._z_w, 0, s)

    # ---- the engine's operations ---------------------------------------------------------------------
    def step(self, sites: np.ndarray, d: np.ndarray, k: int, th: np.ndarray, gamma: float,
             unstable: np.ndarray) -> int:
        """s += G * d[:k] at sites[:k] (deferred where certified), then the unstable sites of the new
        state into unstable[:nu] in increasing flat order (the eager scan's set); returns nu. The sites'
        segments must be exact (they are: the last step's or trigger's syncs, or a flush, found them),
        and th already holds the sites' new thresholds. `unstable` may be `sites`."""
        self._tu = self.prop.uniform_threshold
        self.stats["steps"] += 1
        if self.random_th:
            lazy.fold_thresholds(self.s, th, sites, k, self.geo, self._z_w)
            self.thmax = max(self.thmax, float(th[sites[:k]].max()))
        if self.debug:
            self.prop.apply_sparse(self.eager, sites, d, k)
        lo = self.E - self.Ef
        self._append(sites, d, k)
        hi = self.E - self.Ef
        N = self.N
        if hi > self.period or paths.BOUND_COST * k * self.NB > paths.FLUSH_COST * N:
            return self.flush(th, gamma, unstable)
        z = self.z
        lazy.add_bounds(z.ev_c, z.ev_d, lo, hi, self.geo, self._z_w)
        self.work += self.B * lazy.sync_sources(self.s, th, self._tu, self.g, self.geo, self._z_w, self.Ef,
                                                self.E, sites, k)
        nf, nb, pend = lazy.failing_segments(self.geo, self._z_w, self.E, self.Ef, gamma, self.thmax,
                                             self.pend_abs, self.fail, self.failb)
        self.work += pend * self.B
        if self.work > paths.FLUSH_COST * N:  # the syncs since the last flush cost one
            return self.flush(th, gamma, unstable)
        self.stats["sync_events"] += pend
        self.stats["synced"] += nf
        nu = lazy.sync_segments(self.s, th, self._tu, self.g, self.geo, self._z_w, self.Ef, self.E, self.fail,
                                nf, self.failb, nb, gamma, unstable, 0, True)
        unstable[:nu].sort()
        if self.debug:
            self._check(th, gamma, unstable, nu)
        return nu

    def next_trigger(self, th: np.ndarray, gamma: float) -> tuple[int, float]:
        """(i*, margin): i* = argmin_j (th_j - (s_j + gamma)), first flat index on ties."""
        self._tu = self.prop.uniform_threshold
        i, x, synced, pend, nc = lazy.trigger(self.s, th, self._tu, self.g, self.geo, self._z_w, self.Ef,
                                              self.E, gamma, self.thmax, self.pend_abs, self.fail,
                                              self.candlb, self.blb)
        self.stats["triggers"] += 1
        self.stats["trigger_synced"] += synced
        self.stats["trigger_sync_events"] += pend
        self.stats["trigger_candidates"] += nc
        self.work += pend * self.B
        if self.debug:
            m = th - (self.eager + gamma)
            ie = int(np.argmin(m))
            if ie != i or abs(m[ie] - x) > 1e-12:
                raise LazyBoundViolation(f"trigger {i} (margin {x!r}) != the eager copy's {ie} ({m[ie]!r})")
            self._check_bounds()
        return int(i), float(x)

    def flush(self, th: np.ndarray | None, gamma: float, unstable: np.ndarray | None) -> int:
        """Every pending event onto sf by one FFT, s = sf, every segment exact; with th, the scan's
        unstable sites into unstable[:nu] (flat order). Returns nu (0 without th)."""
        n = self.E - self.Ef
        prop, z = self.prop, self.z
        nu = 0
        if th is None:
            if n:
                prop.apply_fft(self.sf, z.ev_site, z.ev_d, n)
        elif n:
            nu = prop.apply_fft(self.sf, z.ev_site, z.ev_d, n, th, gamma, unstable)
        else:
            nu = prop.scan(self.sf, th, gamma, unstable)
        self.Ef = self.E
        self.mean_f = field_mean(self.sf)
        self.pend_dsum = 0.0
        self.pend_abs = 0.0
        self.work = 0
        self.stats["flushes"] += 1
        if th is not None:
            lazy.all_stats(self.s, th, self._tu, self.geo, self._z_w, self.E, self.sf)
            if self.debug:
                self._check(th, gamma, unstable, nu)
        else:
            self.s[:] = self.sf
            z.eb[:] = self.E
            z.S[:] = 0.0
            z.V[:] = 0.0
            z.su[:] = 0.0
            z.sv[:] = 0.0
            z.nS[:] = 0.0
            z.nV[:] = 0.0
        return nu

    def sync_all(self, th: np.ndarray, gamma: float) -> None:
        """Sync every segment with its pending events (the sparse add; tests: without a flush the field
        is then bitwise the eager sparse path's)."""
        seg = np.arange(self.NS, dtype=np.int64)
        blocks = np.arange(self.NB, dtype=np.int64)
        lazy.sync_segments(self.s, th, self._tu, self.g, self.geo, self._z_w, self.Ef, self.E, seg, self.NS,
                           blocks, self.NB, gamma, self.fail, 0, False)

    def mean(self) -> float:
        """mean(s) of the exact field: the mean at the last flush minus (sum of the pending d) / N
        (sum_r G(r) = -1)."""
        return self.mean_f - self.pend_dsum / self.N

    # ---- internals ------------------------------------------------------------------------------------
    def _append(self, sites: np.ndarray, d: np.ndarray, k: int) -> None:
        lo = self.E - self.Ef
        z = self.z
        if lo + k > z.ev_site.size:
            self._grow(lo, max(2 * z.ev_site.size, lo + k))
            z = self.z
        lazy.add_events(z.ev_site, z.ev_c, z.ev_d, lo, sites, d, k, self.geo)
        self.pend_dsum += float(np.sum(d[:k]))
        self.pend_abs += float(np.sum(np.abs(d[:k])))
        self.E += k

    def _grow(self, n: int, cap: int) -> None:
        """Room for cap events, the first n kept."""
        z = self.z
        ev_site, ev_c, ev_d = np.zeros(cap, dtype=np.int64), np.zeros((3, cap), dtype=np.int64), np.zeros(cap)
        ev_site[:n], ev_c[:, :n], ev_d[:n] = z.ev_site[:n], z.ev_c[:, :n], z.ev_d[:n]
        self.z = z._replace(ev_site=ev_site, ev_c=ev_c, ev_d=ev_d)
        self._z_w = wire(self.z)

    def _check(self, th, gamma, unstable, nu) -> None:
        ue = np.flatnonzero(np.abs(self.eager + gamma) > th)
        if not np.array_equal(ue, unstable[:nu]):
            raise LazyBoundViolation(f"unstable set {unstable[:nu][:8]}... ({nu}) != the eager copy's "
                                     f"{ue[:8]}... ({ue.size})")
        self._check_bounds()

    def _check_bounds(self) -> None:
        """Every site of a deferred segment moved by at most its block's bounds since its sync."""
        z, B = self.z, self.B
        seg = np.arange(self.N) // B
        sel = z.eb[seg] != self.E
        if not np.any(sel):
            return
        r = seg[sel]
        bj = z.segblk[r]
        move = self.eager[sel] - self.s[sel]
        tol = 1e-12
        ds, dw = z.S[bj] - z.su[r] + z.nS[r], z.V[bj] - z.sv[r] + z.nV[r]
        over = np.abs(move - ds) > dw + tol
        if np.any(over):
            i = np.flatnonzero(over)[0]
            j = np.flatnonzero(sel)[i]
            raise LazyBoundViolation(f"site {j} of deferred segment {r[i]} moved {move[i]!r}, bounds "
                                     f"{ds[i]!r} +- {dw[i]!r}")

    # ---- saved state ----------------------------------------------------------------------------------
    def get_state(self) -> dict[str, np.ndarray]:
        n = self.E - self.Ef
        z = self.z
        st = {f"lazy_{a}": getattr(z, a).copy() for a in self._BLOCK + self._SEGMENT}
        st["lazy_sf"] = self.sf.copy()
        st["lazy_ev_site"] = z.ev_site[:n].copy()
        st["lazy_ev_d"] = z.ev_d[:n].copy()
        st.update({f"lazy_{a}": np.array(getattr(self, a)) for a in self._SCALARS})
        st["lazy_B"] = np.array(self.B)
        st["lazy_period"] = np.array(self.period)
        return st

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        if self.eager is not None:
            raise ValueError("debug mode cannot resume a saved state (its eager copy is not saved)")
        for a in self._SCALARS:
            v = np.asarray(state[f"lazy_{a}"])
            setattr(self, a, int(v) if v.dtype.kind == "i" else float(v))
        n = self.E - self.Ef
        z = self.z
        for a in self._BLOCK + self._SEGMENT + ("sf",):
            cur = self.sf if a == "sf" else getattr(z, a)
            v = np.asarray(state[f"lazy_{a}"])
            if v.shape != cur.shape or v.dtype != cur.dtype:
                raise ValueError(f"state entry lazy_{a} has shape {v.shape} / {v.dtype}, expected "
                                 f"{cur.shape} / {cur.dtype}")
            cur[...] = v
        sites = np.asarray(state["lazy_ev_site"])
        d = np.asarray(state["lazy_ev_d"])
        if sites.shape != (n,) or d.shape != (n,):
            raise ValueError(f"state entries lazy_ev_site / lazy_ev_d must hold {n} pending events")
        self._grow(0, max(z.ev_site.size, n))
        z = self.z
        lazy.add_events(z.ev_site, z.ev_c, z.ev_d, 0, sites.astype(np.int64), d.astype(np.float64),
                        n, self.geo)
