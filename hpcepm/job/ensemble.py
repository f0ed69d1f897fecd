"""One `ensembles` entry of a job: its parsed form (Ensemble) and its validation (parse_ensemble)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from ..model import stops, variants
from ..model.sample import SampleParams
from .errors import JobError
from .values import as_int, as_number, check_keys, expand_grid, is_int, no_duplicates

ENSEMBLE_KEYS = ("dim", "L", "R", "M", "samples", "stop")


@dataclass(frozen=True)
class Ensemble:
    """One `ensembles` entry, expanded: every L, every R (or M), sample count per L."""

    dim: int
    L: tuple[int, ...]
    R: tuple[float, ...]
    M: tuple[float, ...] | None
    samples: dict[int, int]
    stop: str = stops.DEFAULT  # the stop rule of its tasks (hpcepm.model.stops); the job's `stop` by default

    def canonical(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "L": list(self.L),
            "R": list(self.R),
            "M": None if self.M is None else list(self.M),
            "samples": {str(L): self.samples[L] for L in self.L},
            "stop": self.stop,
        }


    @property
    def values(self) -> tuple[float, ...]:
        """The control-parameter values: M for a variant scanning M, else R."""
        return self.M if self.M is not None else self.R


def parse_stop(path: str, value: Any) -> str:
    """A `stop` value: a declared rule name (JobError with stops.get's choices and closest one otherwise)."""
    try:
        return stops.get(value).name
    except ValueError as err:  # "stop must be one of ...": the key path replaces the word
        raise JobError(path, str(err).removeprefix("stop ")) from None


def parse_ensemble(path: str, e: Any, variant: str, stop: str = stops.DEFAULT) -> Ensemble:
    """One `ensembles` entry; `stop` is the job's rule, which the entry's own `stop` replaces."""
    check_keys(path, e, ENSEMBLE_KEYS, "dim, L, R, M, samples, stop")
    stop = parse_stop(f"{path}.stop", e.get("stop", stop))
    decl = variants.get(variant)
    rt = decl.uses_M
    for k in ("dim", "L", "samples") + (("M",) if rt else ("R",)):
        if k not in e:
            raise JobError(f"{path}.{k}", "missing")
    dim = as_int(f"{path}.dim", e["dim"])
    if dim not in (2, 3):
        raise JobError(f"{path}.dim", f"must be 2 or 3, got {dim}")
    L_raw = e["L"]
    if isinstance(L_raw, list):
        if not L_raw:
            raise JobError(f"{path}.L", "empty list")
        Ls = tuple(as_int(f"{path}.L[{j}]", v) for j, v in enumerate(L_raw))
    else:
        Ls = (as_int(f"{path}.L", L_raw),)
    no_duplicates(f"{path}.L", Ls)

    if rt:
        if isinstance(e.get("R"), (list, dict)):
            raise JobError(f"{path}.R", f"must be one number for variant {variant} (M is the grid)")
        Rs = (as_number(f"{path}.R", e.get("R", decl.fixed_R)),)
        Ms: tuple[float, ...] | None = expand_grid(f"{path}.M", e["M"])
    else:
        if "M" in e:
            users = ", ".join(variants.m_variants())
            raise JobError(f"{path}.M", f"only used by variant {users} (this job: {variant})")
        Rs, Ms = expand_grid(f"{path}.R", e["R"]), None

    s_raw = e["samples"]
    if isinstance(s_raw, dict):
        for k in s_raw:
            if not is_int(k) or k not in Ls:
                raise JobError(f"{path}.samples.{k}", f"not one of this ensemble's L values {list(Ls)}")
        missing = [L for L in Ls if L not in s_raw]
        if missing:
            raise JobError(f"{path}.samples", f"no sample count for L = {', '.join(map(str, missing))}")
        samples = {L: as_int(f"{path}.samples.{L}", s_raw[L], minimum=1) for L in Ls}
    else:
        n = as_int(f"{path}.samples", s_raw, minimum=1)
        samples = {L: n for L in Ls}

    # One SampleParams per distinct (dim, L, R/M): SampleParams' own checks, re-raised with the key path.
    values = Ms if rt else Rs
    vname = "M" if rt else "R"
    for j, L in enumerate(Ls):
        lpath = f"{path}.L[{j}]" if isinstance(L_raw, list) else f"{path}.L"
        for k, v in enumerate(values):
            vpath = _element_path(f"{path}.{vname}", e[vname], k)
            sample_params(
                {"dim": f"{path}.dim", "L": lpath, "R": f"{path}.R", vname: vpath},
                dim=dim, L=L, R=Rs[0] if rt else v, M=v if rt else None, variant=variant,
            )  # fmt: skip
    return Ensemble(dim=dim, L=Ls, R=Rs, M=Ms, samples=samples, stop=stop)


def _element_path(path: str, spec: Any, k: int) -> str:
    if isinstance(spec, list):
        return f"{path}[{k}]"
    # Grid values increase from start, so only start can break a lower bound.
    return f"{path}.start" if isinstance(spec, dict) else path


def sample_params(paths: dict[str, str], **kw: Any) -> SampleParams:
    """Build a SampleParams; its ValueError ('<param> must ...') becomes a JobError at that param's path."""
    try:
        return SampleParams(**kw)
    except ValueError as err:
        msg = str(err)
        m = re.match(r"^(\w+)", msg)
        param = m.group(1) if m else ""
        rest = msg[len(param) :].lstrip()
        raise JobError(paths.get(param, param), rest if rest.startswith("must") else msg) from None

