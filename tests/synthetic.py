"""Builders of synthetic result files in the layout of docs/FORMAT.md (serial h5py), with known answers.

The columns are hpcepm.results.schema.columns() (the declared layout); the values are chosen here.

`write_results(path, tasks, ...)` writes any set of rows; `scaling_rows(...)` makes rows whose chi_dis
follows a chosen scaling form (`window_rows(...)`: on an R window around each L's R_c(L), as a campaign's
adaptive windows are); `overshoot_curves(...)` plants a stress overshoot below a chosen R.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import h5py
import numpy as np

from hpcepm.results import schema


@dataclass
class Rows:
    """Task rows: per-row arrays (T,) and curves (T, K+1)."""

    dim: np.ndarray
    L: np.ndarray
    R: np.ndarray
    M: np.ndarray
    sample: np.ndarray
    status: np.ndarray
    cpu_s: np.ndarray
    dn_max: np.ndarray
    dsig_max: np.ndarray
    sigma: np.ndarray
    n: np.ndarray
    extra: dict = field(default_factory=dict)  # more columns by name (declared outputs)


def write_results(
    path,
    rows: Rows,
    gamma: np.ndarray,
    *,
    job_hash: str = "a" * 64,
    variant: str = "standard",
    format_name: str = "hpcepm-results",
    format_version: int = 1,
    job_name: str = "synthetic",
    snapshots: dict | None = None,
    rows_as_attr: bool = False,
) -> None:
    """Write a result file. snapshots: {(dim, L): (gamma_s (S,), rows (T_DL,), counts (T_DL, S, L^D))}."""
    T = rows.status.size
    with h5py.File(path, "w") as f:
        f.attrs["format"] = format_name
        f.attrs["format_version"] = np.int64(format_version)
        f.attrs["job_yaml"] = "name: synthetic\n"
        f.attrs["job_hash"] = job_hash
        f.attrs["job_name"] = job_name
        f.attrs["variant"] = variant
        f.attrs["hpcepm_version"] = "0.1.0"
        f.attrs["git_commit"] = "0" * 40
        f.attrs["versions"] = json.dumps({"numpy": np.__version__})
        f.attrs["created"] = "2026-01-01T00:00:00Z"
        f.attrs["updated"] = "2026-01-01T00:00:00Z"
        f.attrs["seed"] = np.int64(1)
        f.attrs["gamma_max"] = float(gamma[-1])
        f.attrs["dgamma"] = float(gamma[1] - gamma[0]) if gamma.size > 1 else 0.0
        g = f.create_dataset("grid/gamma", data=gamma)
        g.make_scale("gamma")
        g.attrs["units"] = "strain"
        g.attrs["long_name"] = "macroscopic shear strain"
        f.attrs["threads"] = np.int64(1)
        done = rows.status == 1
        values = {
            "dim": rows.dim, "L": rows.L, "R": rows.R, "M": rows.M, "sample": rows.sample,
            "status": rows.status, "attempts": np.ones(T), "wall_s": rows.cpu_s, "cpu_s": rows.cpu_s,
            "rank": np.zeros(T), "host": np.array([b"node"] * T), "seed_key": np.zeros((T, 5)),
            "dn_max": rows.dn_max, "dsig_max": rows.dsig_max, "gamma_at_dn_max": np.full(T, 0.1),
            "gamma_at_dsig_max": np.full(T, 0.1), "sigma": rows.sigma, "n": rows.n, **rows.extra,
        }
        for c in schema.columns():
            shape = {"scalar": (T,), "curve": (T, gamma.size), "seed": (T, 5)}[c.kind]
            v = np.asarray(values.get(c.name, np.zeros(shape)))
            if c.group == "obs":  # a writer fills obs only for done rows
                v = np.where(done.reshape((T,) + (1,) * (v.ndim - 1)), v, c.fill)
            ds = f.create_dataset(c.path, data=v.astype(c.dtype))
            ds.attrs["units"] = c.units
            ds.attrs["long_name"] = c.long_name
            if c.kind == "curve":
                ds.dims[1].attach_scale(g)
        if snapshots:
            s = f.create_group("snapshots")
            for (d, L), (sg, srows, counts) in snapshots.items():
                if "gamma" not in s:
                    s.create_dataset("gamma", data=np.asarray(sg, dtype=float))
                s.create_dataset(f"counts_D{d}_L{L}", data=np.asarray(counts, dtype="i4"))
                # the store's layout: task rows in a sibling dataset (the reader also takes an attribute).
                if rows_as_attr:
                    s[f"counts_D{d}_L{L}"].attrs["rows"] = np.asarray(srows, dtype="i8")
                else:
                    s.create_dataset(f"rows_D{d}_L{L}", data=np.asarray(srows, dtype="i8"))


def grid(K: int = 20, gamma_max: float = 1.0) -> np.ndarray:
    return np.arange(K + 1) * (gamma_max / K)


def plain_curves(T: int, gamma: np.ndarray, rng: np.random.Generator, noise: float = 0.01) -> np.ndarray:
    """Monotone loading curves 0.5 (1 - exp(-gamma / 0.1)) + noise: no overshoot."""
    base = 0.5 * (1 - np.exp(-gamma / 0.1))
    return base[None, :] + noise * rng.standard_normal((T, gamma.size))


def overshoot_curves(
    R: np.ndarray,
    gamma: np.ndarray,
    R_o: float,
    rng: np.random.Generator,
    height: float = 0.2,
    noise: float = 0.01,
) -> np.ndarray:
    """Loading curves with a Gaussian bump of `height` at gamma = 0.2 for every row with R <= R_o."""
    c = plain_curves(R.size, gamma, rng, noise)
    bump = height * np.exp(-0.5 * ((gamma - 0.2) / 0.05) ** 2)
    return c + np.where(np.asarray(R)[:, None] <= R_o, bump[None, :], 0.0)


@dataclass
class Scaling:
    """chi_dis(R, L) = N^a F((R - R_c(L)) / R * N^c), F(u) = 1 / (1 + u^2), R_c(N) = Rc_inf - A N^-b."""

    a: float = 0.5
    c: float = 0.25
    Rc_inf: float = 0.6
    A: float = 2.0
    b: float = 0.5
    scale: float = 1.0  # F's amplitude

    def Rc(self, N):
        return self.Rc_inf - self.A * np.asarray(N, float) ** (-self.b)

    def chi(self, R, N):
        u = (np.asarray(R) - self.Rc(N)) / np.asarray(R) * np.asarray(N, float) ** self.c
        return self.scale * np.asarray(N, float) ** self.a / (1 + u**2)

    def fwhm(self, N):
        """Exact FWHM in R: u = +-1 at R = Rc / (1 -+ N^-c)."""
        Rc, w = self.Rc(N), np.asarray(N, float) ** (-self.c)
        return Rc / (1 - w) - Rc / (1 + w)

    def fwhm_r(self, N):
        """Exact FWHM in r = (R - Rc) / R: u = r N^c = +-1, so 2 N^-c, free of the drift of Rc(N)."""
        return 2.0 * np.asarray(N, float) ** (-self.c)


def scaling_rows(
    model: Scaling,
    dim: int,
    Ls,
    Rs,
    samples: int,
    rng: np.random.Generator,
    K: int = 10,
    cpu_per_sample: float = 1.0,
) -> tuple[Rows, np.ndarray]:
    """Rows whose dn_max and dsig_max are Gaussian with N Var = model.chi(R, N) (dsig_max twice smaller)."""
    gamma = grid(K)
    cols: dict[str, list] = {k: [] for k in ("dim", "L", "R", "sample", "dn", "ds", "cpu")}
    for L in Ls:
        N = L**dim
        for R in Rs:
            sd = np.sqrt(model.chi(R, N) / N)
            cols["dim"] += [dim] * samples
            cols["L"] += [L] * samples
            cols["R"] += [R] * samples
            cols["sample"] += list(range(samples))
            cols["dn"] += list(0.3 + sd * rng.standard_normal(samples))
            cols["ds"] += list(0.1 + 0.5 * sd * rng.standard_normal(samples))
            cols["cpu"] += list(cpu_per_sample * N / 64 * (1 + 0.1 * rng.random(samples)))
    T = len(cols["dim"])
    R = np.array(cols["R"], dtype=float)
    rows = Rows(
        dim=np.array(cols["dim"]),
        L=np.array(cols["L"]),
        R=R,
        M=np.full(T, np.nan),
        sample=np.array(cols["sample"]),
        status=np.ones(T, dtype=np.int64),
        cpu_s=np.array(cols["cpu"]),
        dn_max=np.array(cols["dn"]),
        dsig_max=np.array(cols["ds"]),
        sigma=plain_curves(T, gamma, rng),
        n=np.clip(plain_curves(T, gamma, rng), 0, 1),
    )
    return rows, gamma


def window_rows(model: Scaling, dim: int, Ls, u: np.ndarray, samples: int, rng: np.random.Generator,
                K: int = 4) -> tuple[Rows, np.ndarray]:
    """scaling_rows on a window per L: R = Rc(N) / (1 - u N^-c) for the scaling variables u given (u = +-1
    are the half-maximum points), R rounded to 1e-6."""
    parts, gamma = [], grid(K)
    for L in Ls:
        N = L**dim
        Rs = np.round(model.Rc(N) / (1 - np.asarray(u, float) * float(N) ** (-model.c)), 6)
        part, gamma = scaling_rows(model, dim, [L], list(Rs), samples, rng, K=K)
        parts.append(part)
    names = ("dim", "L", "R", "M", "sample", "status", "cpu_s", "dn_max", "dsig_max", "sigma", "n")
    return Rows(*(np.concatenate([getattr(p, f) for p in parts]) for f in names)), gamma


def job_hash(name: str) -> str:
    return hashlib.sha256(name.encode()).hexdigest()
