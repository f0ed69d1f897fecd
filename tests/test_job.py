"""Job files: schema, defaults, validation errors, grids, seeds, model hash, shipped jobs (hpcepm/job.py)."""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from hpcepm.job import jobfile as jobmod
from hpcepm.job.jobfile import (
    PLATEAU_FRACTION,
    Job,
    JobError,
    JobWarning,
    load_job,
    memory_per_worker,
    parse_job,
)
from hpcepm.job.tasks import shard
from hpcepm.model import variants
from hpcepm.model.memory import LAZY_TABLE_TEMP, NEAR_TABLE_TEMP
from hpcepm.model.sample import DEFAULT_GAMMA_MAX, SampleParams

JOBS = Path(__file__).resolve().parent.parent / "jobs"
BASE: dict[str, Any] = {
    "name": "t",
    "seed": 5,
    "gamma_max": 0.5,
    "dgamma": 0.05,
    "ensembles": [{"dim": 2, "L": [8, 12], "R": [0.3, 0.6], "samples": 2}],
}


def _job(tmp_path: Path, data: dict[str, Any] | None = None, **top: Any) -> Job:
    d = copy.deepcopy(BASE if data is None else data)
    d.update(top)
    return parse_job(yaml.safe_dump({k: v for k, v in d.items() if v is not None}), tmp_path)


def _ens(**kw: Any) -> dict[str, Any]:
    e = copy.deepcopy(BASE["ensembles"][0])
    e.update(kw)
    return {k: v for k, v in e.items() if v is not None}


def _error(tmp_path: Path, data: dict[str, Any] | str, key: str, *words: str) -> JobError:
    text = data if isinstance(data, str) else yaml.safe_dump(data)
    with pytest.raises(JobError) as info:
        parse_job(text, tmp_path)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.key == key, str(err)
    msg = str(err)
    if key:
        assert msg.startswith(f"{key}: "), msg
    for w in words:
        assert w in msg, msg
    return err


def _with(**top: Any) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    for k, v in top.items():
        if v is None:
            d.pop(k, None)
        else:
            d[k] = v
    return d


# ------------------------------------------------------------------ defaults and basic parsing


def test_defaults(tmp_path: Path) -> None:
    job = parse_job(
        "seed: 3\nensembles: [{dim: 2, L: 8, R: 0.5, samples: 1}]\n", tmp_path, default_name="demo"
    )
    assert (job.name, job.variant, job.seed, job.threads) == ("demo", "standard", 3, 1)
    assert (job.gamma_max, job.dgamma) == (2.0, 0.01)
    assert job.snapshots == () and job.avalanches is False and job.max_avalanche_steps is None
    assert job.output == tmp_path.resolve() / "demo.h5"
    (t,) = job.tasks()
    assert t.params == SampleParams(dim=2, L=8, R=0.5, gamma_max=2.0, dgamma=0.01)
    assert job.text.startswith("seed: 3")


def test_job_fields_and_task_params(tmp_path: Path) -> None:
    job = _job(tmp_path, threads=2, snapshots=[0.1, 0.4], avalanches=True, max_avalanche_steps=500)
    assert job.n_tasks == len(job.tasks()) == 2 * 2 * 2
    p = job.tasks()[0].params
    assert (p.gamma_max, p.dgamma, p.threads, p.snapshots, p.avalanches, p.max_avalanche_steps) == (
        0.5, 0.05, 2, (0.1, 0.4), True, 500,
    )  # fmt: skip
    assert p.variant == "standard" and p.M is None


def test_tasks_sorted_by_key_not_by_file_order(tmp_path: Path) -> None:
    a = _job(tmp_path, ensembles=[_ens(L=[12, 8], R=[0.6, 0.3])])
    b = _job(tmp_path, ensembles=[_ens(L=[8], R=[0.3, 0.6]), _ens(L=[12], R=[0.3, 0.6])])
    assert [t.key_str for t in a.tasks()] == [t.key_str for t in b.tasks()]
    keys = [t.key for t in a.tasks()]
    assert [k[:3] + (k[4],) for k in keys] == sorted(k[:3] + (k[4],) for k in keys)
    assert a.tasks() == b.tasks() and a.tasks() is not a.tasks()


def test_samples_mapping_per_L(tmp_path: Path) -> None:
    job = _job(tmp_path, ensembles=[_ens(samples={8: 3, 12: 1})])
    counts = {L: sum(t.params.L == L for t in job.tasks()) for L in (8, 12)}
    assert counts == {8: 3 * 2, 12: 1 * 2}
    assert sorted({t.sample for t in job.tasks() if t.params.L == 8}) == [0, 1, 2]


def test_scalar_L_and_R(tmp_path: Path) -> None:
    job = _job(tmp_path, ensembles=[_ens(L=16, R=0.5, samples=3)])
    assert [t.key_str for t in job.tasks()] == ["D2_L16_R0.5_s0", "D2_L16_R0.5_s1", "D2_L16_R0.5_s2"]


def test_yaml_scientific_notation_is_a_float(tmp_path: Path) -> None:
    text = "seed: 1\ngamma_max: 5e-1\ndgamma: 1e-2\nensembles: [{dim: 2, L: 8, R: 5E-1, samples: 1}]\n"
    job = parse_job(text, tmp_path, default_name="x")
    assert (job.gamma_max, job.dgamma, job.tasks()[0].params.R) == (0.5, 0.01, 0.5)


def test_random_thresholds_job(tmp_path: Path) -> None:
    ens = {"dim": 2, "L": 8, "M": {"start": 1.0, "stop": 1.4, "step": 0.2}, "samples": 2}
    job = _job(tmp_path, _with(variant="random_thresholds", ensembles=[ens]))
    ts = job.tasks()
    assert len(ts) == 3 * 2
    assert {t.params.R for t in ts} == {0.45}  # the default R
    assert [t.key[3] for t in ts[::2]] == [1.0, 1.2, 1.4]
    assert all(t.params.M == t.key[3] and t.params.variant == "random_thresholds" for t in ts)
    assert ts[2].seed_key == (2, 2, 8, 1_200_000_000, 0)
    job2 = _job(tmp_path, _with(variant="random_thresholds", ensembles=[dict(ens, R=0.5)]))
    assert {t.params.R for t in job2.tasks()} == {0.5}


def test_force_balanced_job(tmp_path: Path) -> None:
    job = _job(tmp_path, variant="force_balanced")
    assert {t.params.variant for t in job.tasks()} == {"force_balanced"}
    assert {t.seed_key[0] for t in job.tasks()} == {1}


# ------------------------------------------------------------------ conventions


def test_r_grid_formula(tmp_path: Path) -> None:
    def grid(start: float, stop: float, step: float) -> list[float]:
        job = _job(tmp_path, ensembles=[_ens(L=8, R={"start": start, "stop": stop, "step": step})])
        return list(job.ensembles[0].R)

    # decimal arithmetic: exactly the numbers one would write, stop included
    assert grid(0.1, 0.3, 0.1) == [0.1, 0.2, 0.3]
    assert 0.1 + 2 * 0.1 != 0.3  # what plain float arithmetic would have given
    assert grid(0.3, 0.7, 0.1) == [0.3, 0.4, 0.5, 0.6, 0.7]
    assert grid(0.1, 0.8, 0.05)[-1] == 0.8 and len(grid(0.1, 0.8, 0.05)) == 15
    assert grid(0.3, 0.75, 0.1) == [0.3, 0.4, 0.5, 0.6, 0.7]  # stop not on the grid: floor
    assert grid(0.3, 0.7 - 1e-12, 0.1)[-1] == 0.7  # within 1e-9 step of stop: included
    assert grid(0.3, 0.7 - 1e-6, 0.1)[-1] == 0.6
    assert grid(0.5, 0.5, 0.1) == [0.5]
    # a grid and the explicit list of its values give the same tasks and seeds
    a = _job(tmp_path, ensembles=[_ens(R={"start": 0.3, "stop": 0.6, "step": 0.1})])
    b = _job(tmp_path, ensembles=[_ens(R=[0.3, 0.4, 0.5, 0.6])])
    assert a.tasks() == b.tasks()


def test_output_relative_to_job_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sub = tmp_path / "a" / "b"
    sub.mkdir(parents=True)
    (sub / "j.yaml").write_text(yaml.safe_dump(_with(output="../out/r.h5", name=None)))
    monkeypatch.chdir(tmp_path)
    job = load_job("a/b/j.yaml")
    assert job.output == (tmp_path / "a" / "out" / "r.h5").resolve()
    assert job.output.is_absolute()
    assert job.name == "j"  # the file stem
    assert load_job(sub / "j.yaml").output == job.output  # independent of the working directory
    absolute = tmp_path / "x.h5"
    assert _job(tmp_path / "a", output=str(absolute)).output == absolute
    assert _job(sub, output="r.h5").output == sub.resolve() / "r.h5"
    assert _job(sub, output=None).output == sub.resolve() / "t.h5"  # default <name>.h5


def test_model_hash_formula(tmp_path: Path) -> None:
    job = _job(tmp_path)
    model = {
        "schema": 1, "variant": "standard", "seed": 5, "gamma_max": 0.5, "dgamma": 0.05,
        "precision": "float64", "snapshots": [], "avalanches": False, "max_avalanche_steps": None,
    }  # fmt: skip
    assert job.model() == model
    blob = json.dumps(model, sort_keys=True, separators=(",", ":"))
    assert job.model_hash() == hashlib.sha256(blob.encode()).hexdigest()
    assert re.fullmatch(r"[0-9a-f]{64}", job.model_hash())
    c = job.canonical()
    assert c["model"] == model and c["name"] == "t" and c["output"] == str(job.output)
    assert c["ensembles"] == [
        {"dim": 2, "L": [8, 12], "R": [0.3, 0.6], "M": None, "samples": {"8": 2, "12": 2},
         "stop": "gamma_max"}
    ]
    json.dumps(c)  # serializable


def test_memory_per_worker_formula() -> None:
    """model/memory.py's held arrays (2D L = 1024, float64, plain kernel rows) plus the largest transient,
    here the resume (the loaded state and one read buffer of its largest array; on the lazy path, the
    default there, the loaded state and the larger of the bound tables' and the near tables' temporaries)."""
    p = SampleParams(dim=2, L=1024, R=0.5)
    N, n_half, k2, K1 = 1024**2, 1024 * 513, 2 * 1024**2 // 16, 201
    small = 16 * K1 + 8 * 2 * 1024
    held = (16 * N + 8 * N + 8 * k2 + 8 * k2 + 4 * N + small + 8 + (8 * N + 8 * n_half) + 8 * (N + 3 * n_half)
            + 16 * 1024 + (1 << 20))
    state = 16 * N + 8 * k2 + 4 * N + 8 + small + 16 * 1024 + (16 << 10)
    # the lazy path: blocks of 16 x 16 (NB = N / 256), segments of 16 (NS = N / 16), P = N / 512 pending
    # events, room for 2 (P + N / 16) events of 40 bytes, near tables of 256 x 27 x 16 float32 pairs
    NB, NS, P = N // 256, N // 16, N // 512
    held_lazy = 8 * N + 40 * 2 * (P + N // 16) + 8 * N + 8 * 256 * 27 * 16 + 64 * NB + 88 * NS + 8 * 16
    state_lazy = 8 * N + 40 * NB + 64 * NS + 16 * P
    tables = max(LAZY_TABLE_TEMP * N, NEAR_TABLE_TEMP * 8 * 256 * 27 * 256)  # near_tables' at this L
    assert memory_per_worker(p) == held + held_lazy + state + state_lazy + tables
    eager = SampleParams(dim=2, L=1008, R=0.5)  # below paths.LAZY_MIN_L: the eager path
    N, n_half, k2 = 1008**2, 1008 * 505, 2 * 1008**2 // 16
    small = 16 * K1 + 8 * 2 * 1008
    held = (16 * N + 8 * N + 8 * k2 + 8 * k2 + 4 * N + small + 8 + (8 * N + 8 * n_half) + 8 * (N + 3 * n_half)
            + 16 * 1008 + (1 << 20))
    state = 16 * N + 8 * k2 + 4 * N + 8 + small + 16 * 1008 + (16 << 10)
    assert memory_per_worker(eager) == held + state + 8 * N
    # float32 (at most 2^18 sites, float32's max_sites): 2D L = 512, plain kernel rows too; 2 snapshots
    p32 = SampleParams(dim=2, L=512, R=0.5, precision="float32", snapshots=(0.1, 0.2))
    N, n_half, B = 512**2, 512 * 257, 65536
    small = 16 * K1 + 8 * 2 * 512
    held32 = (8 * N + 8 * N + 8 * N // 8 + 8 * B + 12 * N + small + 8 + 4 * N + 4 * (N + 3 * n_half)
              + 16 * 512 + (1 << 20))
    state32 = 8 * N + 8 * B + 12 * N + 8 + small + 16 * 512 + (16 << 10)
    assert memory_per_worker(p32) == held32 + state32 + 8 * N  # the largest array: the snapshot counts


# ------------------------------------------------------------------ seeds and the model hash under changes


def _seeds(job: Job) -> dict[str, tuple]:
    return {t.key_str: (t.seed.entropy, t.seed_key) for t in job.tasks()}


def test_extending_keeps_seeds_and_hash(tmp_path: Path) -> None:
    base = _job(tmp_path)
    more_R = _job(tmp_path, ensembles=[_ens(R=[0.3, 0.45, 0.6, 0.9])])
    more_samples = _job(tmp_path, ensembles=[_ens(samples={8: 5, 12: 3})])
    more_L = _job(tmp_path, ensembles=[_ens(L=[8, 12, 16]), {"dim": 3, "L": 6, "R": 0.5, "samples": 1}])
    renamed = _job(tmp_path, name="other", output="elsewhere.h5")
    old = _seeds(base)
    for ext in (more_R, more_samples, more_L, renamed):
        new = _seeds(ext)
        assert {k: new[k] for k in old} == old
        assert ext.model_hash() == base.model_hash()
    assert len(_seeds(more_R)) == 16 and len(_seeds(more_samples)) == 16 and len(_seeds(more_L)) == 13
    # the yaml text (comments, layout, int vs float spelling) does not enter the hash
    spelled = parse_job("# c\n" + yaml.safe_dump(_with(gamma_max=0.5)).replace("0.5", "5.0e-1"), tmp_path)
    assert spelled.model_hash() == base.model_hash()
    assert _job(tmp_path, gamma_max=1).model_hash() == _job(tmp_path, gamma_max=1.0).model_hash()


@pytest.mark.parametrize(
    "change",
    [
        {"gamma_max": 1.0},
        {"dgamma": 0.025},
        {"variant": "force_balanced"},
        {"seed": 6},
        {"precision": "float32"},
        {"snapshots": [0.25]},
        {"avalanches": True},
        {"max_avalanche_steps": 1000},
    ],
)
def test_model_changes_change_hash(tmp_path: Path, change: dict[str, Any]) -> None:
    assert _job(tmp_path, **change).model_hash() != _job(tmp_path).model_hash()


def test_seed_changes_with_job_seed_and_variant(tmp_path: Path) -> None:
    base = _seeds(_job(tmp_path))
    assert all(_seeds(_job(tmp_path, seed=6))[k] != v for k, v in base.items())
    fb = _seeds(_job(tmp_path, variant="force_balanced"))
    assert all(fb[k][1][0] == 1 and fb[k][1][1:] == v[1][1:] for k, v in base.items())
    states = {t.key_str: tuple(t.seed.generate_state(2)) for t in _job(tmp_path).tasks()}
    assert len(set(states.values())) == len(states)  # every task its own stream


def test_loading_twice_is_identical(tmp_path: Path) -> None:
    a, b = load_job(JOBS / "smoke.yaml"), load_job(JOBS / "smoke.yaml")
    assert a == b and a.model_hash() == b.model_hash()
    for x, y in zip(a.tasks(), b.tasks(), strict=True):
        np.testing.assert_array_equal(x.seed.generate_state(4), y.seed.generate_state(4))


# ------------------------------------------------------------------ validation errors


def test_error_unknown_key_suggests(tmp_path: Path) -> None:
    _error(tmp_path, _with(gama_max=1.0), "gama_max", "unknown key", "did you mean 'gamma_max'?")
    _error(tmp_path, _with(ensembles=[_ens(sample=2, samples=None)]), "ensembles[0].sample", "'samples'")
    grid = {"start": 0.3, "stop": 0.6, "steps": 0.1}
    _error(tmp_path, _with(ensembles=[_ens(R=grid)]), "ensembles[0].R.steps", "did you mean 'step'?")
    err = _error(tmp_path, _with(zzz=1), "zzz", "unknown key", "valid keys")
    assert "did you mean" not in str(err)


def test_error_unknown_variant_suggests(tmp_path: Path) -> None:
    _error(tmp_path, _with(variant="force-balanced"), "variant", "did you mean 'force_balanced'?")


@pytest.mark.parametrize(
    ("top", "key", "words"),
    [
        ({"seed": "abc"}, "seed", ("expected an integer", "str")),
        ({"seed": 1.5}, "seed", ("expected an integer",)),
        ({"seed": True}, "seed", ("expected an integer", "bool")),
        ({"gamma_max": "big"}, "gamma_max", ("expected a number",)),
        ({"dgamma": [0.1]}, "dgamma", ("expected a number",)),
        ({"threads": 1.0}, "threads", ("expected an integer",)),
        ({"avalanches": "yes please"}, "avalanches", ("true or false",)),
        ({"snapshots": 0.1}, "snapshots", ("list",)),
        ({"snapshots": [0.1, "x"]}, "snapshots[1]", ("expected a number",)),
        ({"max_avalanche_steps": 1.5}, "max_avalanche_steps", ("expected an integer",)),
        ({"output": 5}, "output", ("file path",)),
        ({"name": "a b"}, "name", ("letters",)),
        ({"ensembles": {"dim": 2}}, "ensembles", ("non-empty list",)),
        ({"ensembles": []}, "ensembles", ("non-empty list",)),
        ({"ensembles": [5]}, "ensembles[0]", ("expected a mapping",)),
    ],
)
def test_error_wrong_type(tmp_path: Path, top: dict, key: str, words: tuple[str, ...]) -> None:
    _error(tmp_path, _with(**top), key, *words)


@pytest.mark.parametrize(
    ("ens", "key", "words"),
    [
        ({"dim": "2"}, "ensembles[0].dim", ("expected an integer",)),
        ({"L": [8, "12"]}, "ensembles[0].L[1]", ("expected an integer", "'12'")),
        ({"L": 8.0}, "ensembles[0].L", ("expected an integer",)),
        ({"R": [0.3, None]}, "ensembles[0].R[1]", ("expected a number",)),
        ({"R": {"start": 0.3, "stop": "x", "step": 0.1}}, "ensembles[0].R.stop", ("expected a number",)),
        ({"samples": 2.5}, "ensembles[0].samples", ("expected an integer",)),
        ({"samples": {8: 2, 12: "many"}}, "ensembles[0].samples.12", ("expected an integer",)),
    ],
)
def test_error_wrong_type_in_ensemble(tmp_path: Path, ens: dict, key: str, words: tuple[str, ...]) -> None:
    _error(tmp_path, _with(ensembles=[_ens(**ens)]), key, *words)


@pytest.mark.parametrize(
    ("top", "key", "words"),
    [
        ({"seed": -1}, "seed", (">= 0",)),
        ({"seed": 2**63}, "seed", ("2**63",)),
        ({"gamma_max": -1.0}, "gamma_max", (">= 0",)),
        ({"gamma_max": ".inf"}, "gamma_max", ("expected a number",)),
        ({"dgamma": 0.0}, "dgamma", ("> 0",)),
        ({"gamma_max": 0.52}, "gamma_max", ("multiple of dgamma",)),
        ({"threads": 0}, "threads", (">= 1",)),
        ({"snapshots": [0.3, 0.1]}, "snapshots", ("increasing",)),
        ({"snapshots": [0.7]}, "snapshots", ("gamma_max",)),
        ({"max_avalanche_steps": 0}, "max_avalanche_steps", (">= 1",)),
    ],
)
def test_error_out_of_range(tmp_path: Path, top: dict, key: str, words: tuple[str, ...]) -> None:
    _error(tmp_path, _with(**top), key, *words)


def test_error_non_finite(tmp_path: Path) -> None:
    text = yaml.safe_dump(BASE).replace("gamma_max: 0.5", "gamma_max: .inf")
    _error(tmp_path, text, "gamma_max", "finite")
    text = yaml.safe_dump(BASE).replace("- 0.6", "- .nan")
    _error(tmp_path, text, "ensembles[0].R[1]", "finite")


@pytest.mark.parametrize(
    ("ens", "key", "words"),
    [
        ({"dim": 4}, "ensembles[0].dim", ("2 or 3",)),
        ({"L": [8, 2]}, "ensembles[0].L[1]", ("must be an integer >= 4, got 2",)),
        ({"L": 3}, "ensembles[0].L", (">= 4",)),
        ({"R": [0.3, -0.2]}, "ensembles[0].R[1]", ("must be a finite number > 0, got -0.2",)),
        ({"R": 0}, "ensembles[0].R", ("> 0",)),
        ({"R": {"start": 0.0, "stop": 0.5, "step": 0.1}}, "ensembles[0].R.start", ("> 0",)),
        ({"R": {"start": 0.3, "stop": 0.5, "step": -0.1}}, "ensembles[0].R.step", ("> 0",)),
        ({"R": {"start": 0.3, "stop": 0.5, "step": 0}}, "ensembles[0].R.step", ("> 0",)),
        ({"R": {"start": 0.3, "stop": 0.5, "step": 1e-9}}, "ensembles[0].R", ("points",)),
        ({"samples": 0}, "ensembles[0].samples", (">= 1",)),
        ({"samples": {8: 2, 12: 0}}, "ensembles[0].samples.12", (">= 1",)),
    ],
)
def test_error_out_of_range_in_ensemble(tmp_path: Path, ens: dict, key: str, words: tuple[str, ...]) -> None:
    _error(tmp_path, _with(ensembles=[_ens(**ens)]), key, *words)


def test_error_missing_keys(tmp_path: Path) -> None:
    _error(tmp_path, _with(seed=None), "seed", "missing")
    _error(tmp_path, _with(ensembles=None), "ensembles", "missing")
    for k in ("dim", "L", "R", "samples"):
        _error(tmp_path, _with(ensembles=[_ens(**{k: None})]), f"ensembles[0].{k}", "missing")
    _error(tmp_path, _with(ensembles=[_ens(R={"start": 0.3, "step": 0.1})]), "ensembles[0].R.stop", "missing")
    rt = _with(variant="random_thresholds", ensembles=[{"dim": 2, "L": 8, "samples": 1}])
    _error(tmp_path, rt, "ensembles[0].M", "missing")
    with pytest.raises(JobError, match="name: missing"):
        parse_job(yaml.safe_dump(_with(name=None)), tmp_path)


def test_error_empty_grids(tmp_path: Path) -> None:
    _error(tmp_path, _with(ensembles=[_ens(R=[])]), "ensembles[0].R", "empty list")
    _error(tmp_path, _with(ensembles=[_ens(L=[])]), "ensembles[0].L", "empty list")
    grid = {"start": 0.6, "stop": 0.3, "step": 0.1}
    _error(tmp_path, _with(ensembles=[_ens(R=grid)]), "ensembles[0].R", "empty grid", "stop")


def test_error_duplicate_values(tmp_path: Path) -> None:
    _error(tmp_path, _with(ensembles=[_ens(R=[0.3, 0.6, 0.3])]), "ensembles[0].R[2]", "duplicate value 0.3")
    _error(tmp_path, _with(ensembles=[_ens(L=[8, 12, 8])]), "ensembles[0].L[2]", "duplicate value 8")


def test_error_duplicate_tasks(tmp_path: Path) -> None:
    ens = [_ens(), _ens(L=[12, 16], R={"start": 0.5, "stop": 0.7, "step": 0.1})]
    _error(tmp_path, _with(ensembles=ens), "ensembles[1]", "duplicate tasks", "L=12, R=0.6", "ensembles[0]")


def test_error_seed_collision(tmp_path: Path) -> None:
    _error(
        tmp_path, _with(ensembles=[_ens(R=[0.3, 0.3 + 1e-11])]), "ensembles[0].R", "share its seeds", "1e-9"
    )
    ens = [
        {"dim": 2, "L": 8, "M": [1.0], "samples": 1},
        {"dim": 2, "L": 8, "R": 0.5, "M": [1.0], "samples": 1},
    ]
    _error(tmp_path, _with(variant="random_thresholds", ensembles=ens), "ensembles[1].M", "seeded by M")


def test_error_variant_specific_keys(tmp_path: Path) -> None:
    _error(
        tmp_path, _with(ensembles=[_ens(M=[1.0])]), "ensembles[0].M", "only used by variant random_thresholds"
    )
    rt = _with(
        variant="random_thresholds", ensembles=[{"dim": 2, "L": 8, "R": [0.4, 0.5], "M": 1, "samples": 1}]
    )
    _error(tmp_path, rt, "ensembles[0].R", "one number")
    rt = _with(variant="random_thresholds", ensembles=[{"dim": 2, "L": 8, "M": [1.0, -1.0], "samples": 1}])
    _error(tmp_path, rt, "ensembles[0].M[1]", "must be a finite number > 0")


def test_error_samples_mapping(tmp_path: Path) -> None:
    _error(
        tmp_path,
        _with(ensembles=[_ens(samples={8: 2})]),
        "ensembles[0].samples",
        "no sample count for L = 12",
    )
    _error(
        tmp_path, _with(ensembles=[_ens(samples={8: 2, 12: 2, 16: 1})]), "ensembles[0].samples.16", "L values"
    )


def test_error_memory(tmp_path: Path) -> None:
    err = _error(
        tmp_path, _with(ensembles=[_ens(L=[8, 200_000])]), "ensembles[0].L[1]", "L=200000", "per worker"
    )
    assert re.search(r"needs about [0-9.e+]+ GiB", str(err)) and "machine" in str(err)
    need = memory_per_worker(SampleParams(dim=2, L=200_000, R=0.3))
    assert need > jobmod.physical_memory()


def test_error_yaml_problems(tmp_path: Path) -> None:
    _error(tmp_path, "seed: [1, 2\n", "", "invalid YAML", "line")
    _error(tmp_path, "", "", "empty")
    _error(tmp_path, "- 1\n- 2\n", "job", "expected a mapping")
    _error(tmp_path, "seed: 1\nseed: 2\nensembles: []\n", "", "duplicate key 'seed'", "line 2")
    _error(tmp_path, "seed: 1\n3: x\n", "3", "keys must be strings")
    _error(tmp_path, "seed: !!python/object:os.system x\n", "", "invalid YAML")


def test_error_output_is_directory(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    _error(tmp_path, _with(output="d"), "output", "is a directory")


def test_load_job_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(JobError, match="not found"):
        load_job(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_with(gamma_max=-1.0)))
    with pytest.raises(JobError) as info:
        load_job(bad)
    assert str(info.value).startswith(f"{bad}: gamma_max: ") and info.value.key == "gamma_max"
    assert info.value.source == str(bad)


def test_validation_creates_no_file(tmp_path: Path) -> None:
    for d in (_with(gamma_max=-1.0), _with(ensembles=[_ens(L=[8, 200_000])]), _with()):
        try:
            parse_job(yaml.safe_dump(d), tmp_path)
        except JobError:
            pass
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ shipped jobs


@functools.cache
def _shipped(name: str) -> Job:
    """A shipped job, loaded once (the paper jobs hold ~10^5 tasks)."""
    return load_job(JOBS / f"{name}.yaml")


def _count_claims(path: Path) -> list[int]:
    """The task totals a job's comments state ('= N tasks')."""
    return [int(m) for m in re.findall(r"= (\d+) tasks", path.read_text())]


@pytest.mark.parametrize("name", ["smoke", "2d", "3d", "paper-2d", "paper-3d", "random-thresholds",
                                  "random-thresholds-balanced"])
def test_shipped_jobs_load_and_counts_match_comments(name: str) -> None:
    path = JOBS / f"{name}.yaml"
    job = _shipped(name)
    assert job.name == name
    claims = _count_claims(path)
    assert claims, f"{path} states no task count"
    ts = job.tasks()
    assert claims[-1] == len(ts) == job.n_tasks
    if len(claims) > 1:  # per-ensemble-group subtotals add up
        assert sum(claims[:-1]) == claims[-1]
    assert len({t.key_str for t in ts}) == len(ts)
    assert len({(t.seed_key) for t in ts}) == len(ts)
    assert job.output.suffix == ".h5" and job.output.is_absolute()
    parts = [shard(ts, i, 3) for i in range(3)]
    assert sum(len(p) for p in parts) == len(ts)


def test_shipped_job_contents() -> None:
    smoke = _shipped("smoke")
    assert {t.params.L for t in smoke.tasks()} == {8, 12} and len(smoke.ensembles[0].R) == 3
    assert smoke.output == JOBS / "smoke.h5" and 0.5 <= smoke.gamma_max <= 1.0
    for name, dim in (("2d", 2), ("3d", 3)):
        job = _shipped(name)
        assert job.output == JOBS.parent / "results" / f"{name}.h5"
        assert all(e.dim == dim for e in job.ensembles)
        Rs = sorted({t.params.R for t in job.tasks()})
        assert len(Rs) >= 10 and len({t.params.L for t in job.tasks()}) >= 3
        lo, hi = (0.4, 0.7) if dim == 2 else (0.3, 0.6)
        assert Rs[0] < lo and Rs[-1] > hi  # spans the crossover
    p2 = _shipped("paper-2d")
    assert sorted({t.params.L for t in p2.tasks()}) == [256, 512, 1024, 2048, 4096]
    p3 = _shipped("paper-3d")
    assert sorted({t.params.L for t in p3.tasks()}) == [48, 64, 80, 104, 128, 164]
    # sample counts per (L, R) within the paper's ranges
    ranges2 = {256: (1000, 2000), 512: (400, 600), 1024: (400, 600), 2048: (200, 400), 4096: (100, 200)}
    ranges3 = {
        48: (800, 2000),
        64: (800, 1000),
        80: (800, 1000),
        104: (400, 1000),
        128: (200, 500),
        164: (100, 200),
    }
    # the high wings (full curves, for R_o): the samples that give the overshoot's standard error of the
    # smallest L (README, "High-wing sample counts"): n_ref (L / L_ref)^(-2a) to the nearest 10, >= 40
    wing = {2: (256, 1000, 0.83), 3: (48, 800, 1.24)}
    for job, ranges in ((p2, ranges2), (p3, ranges3)):
        for e in job.ensembles:
            for L, n in e.samples.items():
                if e.stop == "gamma_max":
                    L_ref, n_ref, a = wing[e.dim]
                    want = max(40, round(n_ref * (L / L_ref) ** (-2 * a) / 10) * 10)
                    assert n == min(want, ranges[L][0]), (job.name, L, n, want)
                else:
                    assert ranges[L][0] <= n <= ranges[L][1], (job.name, L, n)
                    assert e.stop == "dn_final", (job.name, L)
        assert all(math.isfinite(t.params.R) for t in job.tasks()[:10])


# ------------------------------------------------------------------ variant revision and yield warning


def test_variant_revision(tmp_path: Path) -> None:
    # Convention: a variant's revision > 0 joins the model part, so a result file written before the
    # force-balanced start or the random-threshold maxima changed is refused; standard keeps its hash.
    fb = _job(tmp_path, variant="force_balanced")
    assert fb.model()["variant_revision"] == 2
    ens = [{"dim": 2, "L": 8, "M": 1.0, "samples": 1}]
    rt = _job(tmp_path, _with(variant="random_thresholds", ensembles=ens))
    assert rt.model()["variant_revision"] == 2
    assert "variant_revision" not in _job(tmp_path).model()


# Model hashes on main before the engine path joined the model part (hpcepm 0.2's, measured there).
MAIN_HASH_BASE = "78e32ce39d48f4822f74972954ad5ca2649c5f405c9395f61127c7ff32011024"
MAIN_HASH_SHIPPED = {"smoke": "1500c55ccea7fd6ac02addc06e37d8e751923f5192676d8e0b4960e576ba58d4",
                     "2d": "508d1a61cf2f5e0b45884ccfcdde4a6ffee64fe44700240594526690850be48e",
                     "3d": "d7e6b7fdbf02c29b99a30fbc5bf654e8694e6a0111775e79048657d9de500715",
                     "paper-2d": "beed74b0228b97c478e0eda22968f6c52691979f35c39f9fe4d4debbdeba11d8",
                     "paper-3d": "208d1320f621bf2f61b10f35120c12863e3aee8aa7ac62092db8fe8e8514beac"}


def test_engine_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Convention (engine path): a job with a lattice that runs the lazy path gains "engine_path" =
    # paths.identity() | the switch, so an eager-path file at those sizes is refused; every all-eager job
    # keeps the hash it had before (pinned against main's hashes).
    from hpcepm.model import paths

    assert _job(tmp_path).model_hash() == MAIN_HASH_BASE and "engine_path" not in _job(tmp_path).model()
    for name in ("smoke", "2d", "3d"):
        assert load_job(JOBS / f"{name}.yaml").model_hash() == MAIN_HASH_SHIPPED[name], name
    entry = paths.identity() | {"lazy_min_L": {"2": 1024, "3": 48}}
    lazy = _job(tmp_path, ensembles=[_ens(L=[8, 1024])])
    assert lazy.model()["engine_path"] == entry and lazy.model_hash() != MAIN_HASH_BASE
    # the rule, not the lattice list: more lazy lattices (or a 3D one) keep the hash
    more = _job(tmp_path, ensembles=[_ens(L=[8, 1024, 2048]), {"dim": 3, "L": 48, "R": 0.5, "samples": 1}])
    assert more.model_hash() == lazy.model_hash()
    assert _job(tmp_path, ensembles=[{"dim": 3, "L": 48, "R": 0.5, "samples": 1}]).model_hash() == \
        lazy.model_hash()
    # lattices the lazy path cannot run stay eager: L not a multiple of the block side, float32, L < min
    assert "engine_path" not in _job(tmp_path, ensembles=[_ens(L=[1032])]).model()
    f32 = [{"dim": 3, "L": 48, "R": 0.5, "samples": 1}]
    assert "engine_path" not in _job(tmp_path, _with(precision="float32", ensembles=f32)).model()
    small3 = [{"dim": 3, "L": 44, "R": 0.5, "samples": 1}]
    assert "engine_path" not in _job(tmp_path, ensembles=small3).model()
    # the paper jobs change their hash, and still share it with their pilots
    for d in (2, 3):
        paper = load_job(JOBS / f"paper-{d}d.yaml")
        assert paper.model()["engine_path"] == entry
        assert paper.model_hash() != MAIN_HASH_SHIPPED[f"paper-{d}d"]
        assert load_job(JOBS / f"paper-{d}d-pilot.yaml").model_hash() == paper.model_hash()
        # --refine reads an all-eager pilot's file (the same dynamics): the old hash is among those
        assert paper.same_dynamics_hashes() == {paper.model_hash(), MAIN_HASH_SHIPPED[f"paper-{d}d"]}
        assert not paper.accepts_hash(MAIN_HASH_SHIPPED[f"paper-{d}d"])  # but never written into
    assert _job(tmp_path).same_dynamics_hashes() == {MAIN_HASH_BASE}
    # a constant that moves the lazy path's bits, or its switch, moves the hash of lazy jobs only
    lazy_hash = lazy.model_hash()  # Job.model() reads paths' constants at each call
    monkeypatch.setattr(paths, "PERIOD_DIV", 2 * paths.PERIOD_DIV)
    assert lazy.model_hash() != lazy_hash
    monkeypatch.undo()
    monkeypatch.setitem(paths.LAZY_MIN_L, 3, 64)
    assert lazy.model_hash() != lazy_hash
    assert _job(tmp_path).model_hash() == MAIN_HASH_BASE


def test_engine_path_identity_covers_every_constant_of_paths(tmp_path: Path) -> None:
    # docs/ARCHITECTURE.md, "An engine path": every constant of hpcepm.model.paths that steers the lazy
    # path's decisions is in the model part of a lazy job (identity() or the switch): a new constant
    # must be added there or named here as one that changes no bit.
    from hpcepm.model import paths

    changes_no_bit = {"EAGER", "LAZY", "PATHS"}
    consts = {k for k, v in vars(paths).items() if k.isupper() and not callable(v)} - changes_no_bit
    entry = _job(tmp_path, ensembles=[_ens(L=[1024])]).model()["engine_path"]
    assert {k.lower() for k in consts} == {k.lower() for k in entry}, (sorted(consts), sorted(entry))


def test_default_gamma_max() -> None:
    # Convention (default gamma_max): 2.0, past every measured mean yield strain (<= 1 as R -> 0), so the
    # analysis' plateau window (the last 20%) starts after yielding for every declared variant.
    assert DEFAULT_GAMMA_MAX == 2.0 and SampleParams(dim=2, L=8, R=0.3).gamma_max == 2.0
    for v in variants.DECLARED:
        for table in v.yield_strain.values():
            assert max(g for _, g in table) <= (1 - PLATEAU_FRACTION) * DEFAULT_GAMMA_MAX


@pytest.mark.parametrize(
    "gamma_max, R, expect",
    [(0.5, 0.05, "below the measured yield strain ~0.82"), (0.9, 0.05, "plateau window"), (2.0, 0.05, None),
     (0.5, 0.6, "plateau window"), (0.7, 0.6, None)],
)
def test_yield_warning(tmp_path: Path, gamma_max: float, R: float, expect: str | None) -> None:
    # Convention (yield warning): gamma_max < gamma_y(x_min), or 0.8 gamma_max < gamma_y(x_min).
    text = (f"name: w\nseed: 1\ngamma_max: {gamma_max}\ndgamma: 0.01\n"
            f"ensembles: [{{dim: 2, L: 8, R: [{R}, 1.0], samples: 1}}]\n")
    if expect is None:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert parse_job(text, tmp_path).warnings == ()
        return
    with pytest.warns(JobWarning, match=expect):
        job = parse_job(text, tmp_path)
    assert len(job.warnings) == 1 and f"R={R:g}" in job.warnings[0]


def test_yield_warning_random_thresholds_uses_largest_M(tmp_path: Path) -> None:
    # The brittle end of a random-threshold scan is its largest M (smallest x = 1/M): yield ~0.73 at M 1.5.
    text = ("name: w\nseed: 1\nvariant: random_thresholds\ngamma_max: 0.6\ndgamma: 0.01\n"
            "ensembles: [{dim: 2, L: 8, M: [0.7, 1.5], samples: 1}]\n")
    with pytest.warns(JobWarning, match="M=1.5"):
        parse_job(text, tmp_path)
