"""What a finished sample reports, declared once: every per-task value the engine computes.

Plain data, no HDF5 (the physics core owns what it computes). The result file's columns
(hpcepm/results/schema.py builds them from `declared()`), the store's row writer, hpcepm-merge, the
analysis reader (`CampaignData.columns`) and the hpcepm-run files all follow these declarations.

An `Output`:

    name       dataset (attribute, in hpcepm-run files) name; unique
    dtype      numpy dtype of the stored value: "f8", "i8", "i4"
    kind       "scalar": one value per task, (T,) in the file; "curve": one value per strain grid point
               gamma_k, (T, K+1), dimension 1 attached to /grid/gamma (a shorter curve leaves a fill tail)
    group      "obs": what the physics measures (the analysis reads it); "tasks": how the run went
               (counters, invariant checks, timings)
    units, long_name   the dataset's attributes
    fill       the stored value until the task is done: NaN for floats, -1 for counts
    source     how a Result carries it: "attr" Result.<name>, "counter" Result.counters[name],
               "extra" Result.extra[name]
    compute    source "extra" only: compute(sim) -> value, called by Simulation.result() on the finished
               engine state (hpcepm.model.engine.Simulation: sim.params, sim.s the local stresses, ...)
    run        True: records how the task ran (timings), not what it computed; two runs of one task may
               differ there (merge does not compare it, bitwise checks skip it)
    required   True: a result file without it is broken. False (the default for extras): files written
               before it was declared lack it; readers then see `fill`, and reopening such a file for a
               campaign adds the column (rows done before have `fill` there)
    read_as    dtype the analysis reader gives it (CampaignData.columns[name])

Adding an observable: append an Output with source "extra" and its `compute` to EXTRAS below (every
process of a campaign, merge and analysis then sees it). `register()` does the same at run time, for one
process (tests, notebooks). Nothing else changes: the store, merge and reader follow the declaration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .sample import COUNTERS

KINDS = ("scalar", "curve")
GROUPS = ("obs", "tasks")
SOURCES = ("attr", "counter", "extra")


@dataclass(frozen=True)
class Output:
    """One declared per-task value (module docstring)."""

    name: str
    dtype: str
    kind: str
    group: str
    units: str
    long_name: str
    fill: Any
    source: str = "extra"
    compute: Callable[[Any], Any] | None = None
    run: bool = False
    required: bool = False
    read_as: str = "f8"

    def __post_init__(self) -> None:
        for field_name, value, allowed in (("kind", self.kind, KINDS), ("group", self.group, GROUPS),
                                           ("source", self.source, SOURCES)):
            if value not in allowed:
                raise ValueError(f"output {self.name!r}: {field_name} must be one of {allowed}, "
                                 f"got {value!r}")
        if (self.source == "extra") != (self.compute is not None):
            raise ValueError(f"output {self.name!r}: a compute function goes with source 'extra', "
                             "and only there")
        if not self.name.isidentifier():
            raise ValueError(f"output name must be an identifier, got {self.name!r}")

    def value(self, result: Any) -> Any:
        """This output's value in a Result; an extra the Result lacks (computed by another engine, e.g.
        the reference implementation) reads as `fill`."""
        if self.source == "attr":
            return getattr(result, self.name)
        if self.source == "counter":
            return result.counters[self.name] if self.required else result.counters.get(self.name, self.fill)
        return result.extra.get(self.name, self.fill)


def _builtin(name: str, dtype: str, kind: str, group: str, units: str, long_name: str, *,
             source: str = "attr", run: bool = False) -> Output:
    fill = math.nan if dtype.startswith("f") else -1
    return Output(name, dtype, kind, group, units, long_name, fill, source=source, run=run, required=True)


_COUNTER_TEXT = {
    "triggers": "AQS triggers (strain increments to the next instability)",
    "steps": "avalanche steps, each trigger's own step included",
    "events": "plastic events (site yields)",
    "fft_steps": "propagator applications by FFT convolution",
    "sparse_steps": "propagator applications by sparse shifted-kernel sums",
    "sparse_events": "plastic events of the sparse steps (-1: unknown, a run resumed from an older state)",
}
# Counters declared after files were first written (not required: such a file lacks the column and its
# readers see the fill, -1; reopening it adds the column).
_LATER_COUNTERS = frozenset({"sparse_events"})
# Counters of how a task ran rather than of what it computed (Output.run): sparse_events of one task is -1
# after a resume from a state saved before the counter existed, its own value otherwise, so two copies of
# a done row (hpcepm-merge's duplicate shards) may differ there with equal physics.
_RUN_COUNTERS = frozenset({"sparse_events"})


def _counter(name: str) -> Output:
    return Output(name, "i8", "scalar", "tasks", "1", _COUNTER_TEXT[name], -1, source="counter",
                  run=name in _RUN_COUNTERS, required=name not in _LATER_COUNTERS, read_as="f8")

# The engine's own results (attributes of Result). Order: the file's column order.
BUILTIN: tuple[Output, ...] = (
    _builtin("sigma", "f8", "curve", "obs", "1",
             "macroscopic stress mean(sigma_i) on the strain grid (shear modulus 1)"),
    _builtin("n", "f8", "curve", "obs", "1",
             "max over lattice lines of the fraction of sites yielded at least once in AQS steps (from the "
             "end of the preparation), on the strain grid"),
    _builtin("dn_max", "f8", "scalar", "obs", "1", "largest jump of n over one AQS step (Delta n_max)"),
    _builtin("dsig_max", "f8", "scalar", "obs", "1", "largest avalanche stress drop (Delta sigma_max)"),
    _builtin("gamma_at_dn_max", "f8", "scalar", "obs", "strain", "strain of the largest jump of n"),
    _builtin("gamma_at_dsig_max", "f8", "scalar", "obs", "strain", "strain of the largest stress drop"),
    # The relaxation of an unstable start at gamma = 0 (random_thresholds, M < 1): no AQS step, so recorded
    # apart from the maxima and from n (observables.py). Not required: files written before it lack it.
    Output("dn_initial", "f8", "scalar", "obs", "1",
           "n of the relaxation of the initial state at gamma = 0 alone, not an AQS step and not in n "
           "(0: stable start)",
           math.nan, source="attr"),
    Output("dsig_initial", "f8", "scalar", "obs", "1",
           "stress drop of the relaxation of the initial state at gamma = 0 (0: stable start)",
           math.nan, source="attr"),
    # The stop rule (hpcepm.model.stops). Not required: files written before it lack it; their done rows read
    # stop = -1 (stops.LEGACY_CODE), which means a run to gamma_max.
    Output("stop", "i4", "scalar", "obs", "1",
           "code of the stop rule the sample ran with (0 gamma_max: full curves; 1 dn_final: ended once "
           "Delta n_max was final)", -1, source="attr", read_as="i8"),
    Output("gamma_stop", "f8", "scalar", "obs", "strain",
           "strain of the last AQS step run (gamma_max for a sample run to gamma_max)", math.nan,
           source="attr"),
    _builtin("wall_s", "f8", "scalar", "tasks", "s", "wall-clock time of the task's engine run", run=True),
    _builtin("cpu_s", "f8", "scalar", "tasks", "s", "CPU time of the task's engine run (all threads)",
             run=True),
    *(_counter(c) for c in COUNTERS),
    _builtin("residual_mean_stress", "f8", "scalar", "tasks", "1",
             "|mean(sigma) - (mean(sigma_0) + gamma - sum(d)/N)| at the end"),
    _builtin("residual_line_means", "f8", "scalar", "tasks", "1",
             "max drift of the invariant line-mean differences"),
    _builtin("fft_switch", "i4", "scalar", "tasks", "sites",
             "number of yielding sites from which the FFT path is used"),
)

# The fields of an avalanche record (sample.AVALANCHE_DTYPE): (units, long_name).
AVALANCHE_FIELDS = {
    "gamma": ("strain", "strain at which the avalanche was triggered"),
    "events": ("1", "site yields in the avalanche"),
    "sites": ("1", "distinct sites that yielded"),
    "dsig": ("1", "stress drop: sum of the increments / N (shear modulus 1)"),
    "dn": ("1", "jump of n over the AQS step (n from the end of the preparation)"),
}

# Observables computed from the finished engine state (source "extra"): declare new ones here.
EXTRAS: tuple[Output, ...] = ()

_registered: dict[str, Output] = {}


def declared() -> tuple[Output, ...]:
    """Every output, in file column order: BUILTIN, EXTRAS, then those registered at run time."""
    return (*BUILTIN, *EXTRAS, *_registered.values())


def extras() -> tuple[Output, ...]:
    """The outputs computed by a `compute` function (source "extra")."""
    return tuple(o for o in declared() if o.source == "extra")


def register(output: Output) -> Output:
    """Declare an extra output for this process (ValueError if the name is taken); returns it."""
    if output.source != "extra":
        raise ValueError(f"output {output.name!r}: only source 'extra' outputs can be registered")
    if any(o.name == output.name for o in declared()):
        raise ValueError(f"output {output.name!r}: already declared")
    _registered[output.name] = output
    return output


def unregister(name: str) -> None:
    """Forget an output registered by `register` (KeyError if there is none)."""
    del _registered[name]


def compute_extras(sim: Any) -> dict[str, Any]:
    """{name: compute(sim)} over the extra outputs: what Simulation.result() puts in Result.extra."""
    return {o.name: o.compute(sim) for o in extras()}


def result_fields(values: Mapping[str, Any]) -> dict[str, Any]:
    """Result keyword arguments from {output name: value} (a reader's view of one task): attribute
    outputs as themselves, counters in `counters`, extras in `extra`. Names not declared are ignored."""
    out: dict[str, Any] = {"counters": {}, "extra": {}}
    for o in declared():
        if o.name not in values:
            continue
        if o.source == "attr":
            out[o.name] = values[o.name]
        else:
            out["counters" if o.source == "counter" else "extra"][o.name] = values[o.name]
    return out


__all__ = ["Output", "BUILTIN", "EXTRAS", "AVALANCHE_FIELDS", "declared", "extras", "register", "unregister",
           "compute_extras", "result_fields"]
