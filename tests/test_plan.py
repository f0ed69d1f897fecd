"""The planner (hpcepm/plan): memory inventory against the engine's arrays, result-file size against a real
file, the cost model's fit and JSON, the SLURM shape, and `hpcepm-campaign JOB --plan` end to end."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hpcepm.cli.campaign import main as campaign_main
from hpcepm.job.jobfile import load_job, parse_job
from hpcepm.model.engine import Simulation
from hpcepm.model.sample import SampleParams
from hpcepm.plan import memory
from hpcepm.plan.calibrate import PACKAGED, load_model, points_from_results
from hpcepm.plan.costmodel import CostModel, build
from hpcepm.plan.counts import COUNTS, Point, fit_count
from hpcepm.plan.machinefit import MachineFit
from hpcepm.plan.slurm import (
    PlanError,
    array_size,
    makespan,
    parse_mem,
    parse_slurm,
    parse_time,
    shard_max,
)
from hpcepm.results import hdf5 as st

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}


# ------------------------------------------------------------------------------------------- memory


@pytest.mark.parametrize(
    "dim,L,variant,snaps,aval,precision",
    [
        (2, 64, "standard", 0, False, "float64"),  # plane table
        (2, 128, "standard", 2, True, "float64"),  # doubled rows, snapshots, avalanche marks
        (2, 256, "standard", 1, False, "float32"),  # float32: doubled rows of the float32 copy of g
        (3, 16, "random_thresholds", 0, False, "float64"),
        (3, 12, "standard", 1, False, "float32"),
    ],
)
def test_memory_inventory_matches_the_engine(dim, L, variant, snaps, aval, precision):
    """model.memory's held arrays against a real engine's: the fields, sites, draw blocks and recorder
    arrays exactly (before any step grows them), the kernel tables and FFT buffers at least as large as
    the propagator's own (Propagator.table_bytes)."""
    from hpcepm.model import memory as engine_memory

    est = memory.estimate(dim, L, variant=variant, snapshots=snaps, avalanches=aval, K=20,
                          precision=precision)
    part = {}
    for a in est.arrays:
        if a.phase == "held":
            part[a.name] = part.get(a.name, 0) + a.nbytes
    rt = variant == "random_thresholds"
    p = SampleParams(dim=dim, L=L, R=0.45, variant=variant, M=0.9 if rt else None, gamma_max=0.2,
                     dgamma=0.01, precision=precision, avalanches=aval,
                     snapshots=tuple(0.2 * (i + 1) / (snaps + 1) for i in range(snaps)))
    sim = Simulation(p, 0)
    rec = sim.rec
    assert part["s, th"] == sim.s.nbytes + sim.th.nbytes
    assert part["sites (int64)"] == sim._sites.nbytes
    assert part["eta block"] >= sim._eta.buf.nbytes and part["threshold block"] >= sim._z.buf.nbytes
    assert part["increments d"] >= sim._d.nbytes
    assert part["yield counts (int32)"] == rec.counts.nbytes
    assert part["snapshot counts (int32)"] == rec.snap_counts.nbytes
    assert part["avalanche marks (int64)"] == rec.mark.nbytes
    curves = rec.sig_grid.nbytes + rec.n_grid.nbytes + rec.line_counts.nbytes
    assert part["grid curves, line counts"] == curves
    sim.prop.apply_fft(sim.s, sim._sites, sim._d, 0)  # the FFT plan every run builds (adds zero)
    tables = part["layout table"] + part["real buffer, half-spectrum, Ghat / N"] + part["row minima"]
    assert tables >= sim.prop.table_bytes()
    if precision == "float64":
        from hpcepm.model.kernel import make_kernel

        k = make_kernel(dim, L)
        assert part["g, Ghat (make_kernel)"] == k.g.nbytes + k.ghat.nbytes
    else:
        assert part["g, Ghat (make_kernel)"] == 0  # float32 keeps only its tables
    assert sum(part.values()) == est.held == engine_memory.held_bytes(est.arrays)


def test_memory_state_is_the_saved_state():
    """model.memory.state_arrays against save_state: the large arrays exactly, the rest within
    STATE_SMALL; for float64 and float32, with snapshots and avalanches."""
    from hpcepm.model import memory as engine_memory

    for precision, snaps, aval in (("float64", (), False), ("float32", (0.05, 0.1), True)):
        p = SampleParams(dim=2, L=64, R=0.3, gamma_max=0.2, dgamma=0.01, precision=precision,
                         snapshots=snaps, avalanches=aval)
        sim = Simulation(p, np.random.SeedSequence(3))
        sim.advance(0.15)
        state = sim.save_state()
        decl = {a.name: a.nbytes for a in engine_memory.state_arrays(p)}
        assert decl["s"] == state["s"].nbytes and decl["th"] == state["th"].nbytes
        assert decl["yield counts (int32)"] == state["rec_counts"].nbytes
        assert decl["snapshot counts (int32)"] == state["rec_snap_counts"].nbytes
        assert decl["avalanche marks (int64)"] == state["rec_mark"].nbytes
        assert decl["eta block"] >= state["eta_buf"].nbytes
        assert decl["threshold block"] >= state["z_buf"].nbytes
        assert decl["avalanche records"] >= state["rec_avalanches"].nbytes
        assert sum(a.nbytes for a in state.values()) <= sum(decl.values())


def test_memory_state_of_the_lazy_path_is_its_saved_state():
    """The lazy path's lazy_* entries (3D L = 48, its default from there): sf, the per-block and the
    per-segment arrays exactly, the pending events within their bound P, mid-run and at the end."""
    from hpcepm.model import memory as engine_memory

    p = SampleParams(dim=3, L=48, R=0.3, gamma_max=0.4, dgamma=0.01)
    decl = {a.name: a.nbytes for a in engine_memory.state_arrays(p) if a.part == "lazy"}
    period = engine_memory.lazy_events(3, 48)[0]
    sim = Simulation(p, np.random.SeedSequence(3))
    for g in (0.1, 0.2, 0.3):
        sim.advance(g)
        state = sim.save_state()
        assert sim.path == "lazy" and int(state["path"]) == 1
        nbytes = {k: v.nbytes for k, v in state.items()}
        assert decl["lazy_sf"] == nbytes["lazy_sf"]
        assert decl["lazy_S, _V, _keyU, _keyD, _smaxb (per block)"] == sum(
            nbytes[f"lazy_{a}"] for a in ("S", "V", "keyU", "keyD", "smaxb"))
        assert decl["lazy_eb, _umin, _lmin, _smax, _su, _sv, _nS, _nV (per segment)"] == sum(
            nbytes[f"lazy_{a}"] for a in ("eb", "umin", "lmin", "smax", "su", "sv", "nS", "nV"))
        assert state["lazy_ev_site"].size <= period
        pending = decl["lazy_ev_site, lazy_ev_d (pending events)"]
        assert nbytes["lazy_ev_site"] + nbytes["lazy_ev_d"] <= pending
        big = sum(n for k, n in nbytes.items() if k.startswith("lazy_") and n > 64)
        assert big <= sum(decl.values())
        assert sum(nbytes.values()) <= sum(a.nbytes for a in engine_memory.state_arrays(p))


def test_memory_peak_rss_within_15_percent(tmp_path):
    """The estimate against the peak RSS of a fresh worker-like process on 2D L = 512 (engine, FFT plan,
    a checkpoint written and read back): within 15 % (the larger sizes are in benchmarks/plan_validation)."""
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.plan_validation", "--rss", "2", "512"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1200,  # a hang guard only: a cold kernel cache on a loaded 2-core machine took > 300 s
        env=ENV,
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    est = memory.estimate(2, 512, baseline=r["baseline_rss"], K=r["K"]).peak
    assert r["peak_rss"] <= est < 1.15 * r["peak_rss"], (est, r)


def test_job_peak_carry_holds_for_any_order():
    """carry(X) = sum over the caches c of the OTHERS[c] largest other shapes' cached_c (plan/memory.py):
    kernels 16 + 1 (the other table's float64 rows are its kernel's g), 1 other table, 4 FFT plans, the
    lru sizes of the engine (model.memory.CACHED). The job peak is the same for every order of the shapes;
    it is at least what the three lru caches hold of the other shapes in every order a worker can run 6
    shapes in (each run: _table, then _fft_plan at the first FFT step, each asking make_kernel on a miss),
    and equal to it for one of them. The largest "other" table is L = 64's plane table (4 MiB), not a
    larger L's (2D float64 L >= 256 reads the kernel's own g: 0 bytes of table)."""
    import itertools
    from collections import OrderedDict

    from hpcepm.model import kernel, propagator
    from hpcepm.model.memory import CACHED

    assert CACHED == {"kernel": kernel.make_kernel.cache_info().maxsize,
                      "table": propagator._table.cache_info().maxsize,
                      "fft": propagator._fft_plan.cache_info().maxsize}
    assert memory.OTHERS == {"kernel": 17, "table": 1, "fft": 4}
    ps = [SampleParams(dim=2, L=L, R=0.3) for L in (16, 32, 64, 128, 256, 512)]
    est = {p.L: memory.estimate_task(p) for p in ps}
    peak, where = memory.job_peak_bytes(ps)
    assert memory.job_peak_bytes(ps[::-1]) == memory.job_peak_bytes(ps[2:] + ps[:2]) == (peak, where)

    def largest(c, others, k):
        return sum(sorted((est[L].cached[c] for L in others), reverse=True)[:k])

    want = {X: est[X].peak + sum(largest(c, [L for L in est if L != X], k)
                                 for c, k in (("kernel", 17), ("table", 1), ("fft", 4))) for X in est}
    assert (peak, where) == (max(want.values()), (2, 512))
    assert peak > est[512].peak + est[256].cached["kernel"] + est[256].cached["fft"]
    assert memory.job_peak_bytes(ps[-1:])[0] == est[512].peak

    def touch(cache, key, size):  # functools.lru_cache: a hit or a new entry becomes the newest
        hit = key in cache
        cache[key] = True
        cache.move_to_end(key)
        while len(cache) > size:
            cache.popitem(last=False)
        return hit

    worst = 0
    for order in itertools.permutations(est):
        caches = {c: OrderedDict() for c in CACHED}
        for X in order:  # X's Propagator asks its table; before X's first FFT step, what is held of others:
            if not touch(caches["table"], X, CACHED["table"]):
                touch(caches["kernel"], X, CACHED["kernel"])
            held = sum(est[L].cached[c] for c in CACHED for L in caches[c] if L != X)
            worst = max(worst, est[X].peak + held)
            if not touch(caches["fft"], X, CACHED["fft"]):
                touch(caches["kernel"], X, CACHED["kernel"])
    assert peak == worst, (peak, worst)  # reached by 16, 256, 128, 32, 64, 512 (64: the largest table)


# A fresh process runs the tasks of a real job in the campaign's own order (todo_order by the planner's
# predicted seconds) and reports, by tracemalloc (numpy's arrays), what stays allocated between tasks
# (the caches) and each task's peak.
_ORDER_PROBE = r"""
import gc, json, sys, tracemalloc
from pathlib import Path
from hpcepm.campaign.scheduler import todo_order
from hpcepm.cli.campaign import predicted_seconds
from hpcepm.job.jobfile import parse_job
from hpcepm.model.engine import Simulation, warm_up

job = parse_job(sys.stdin.read(), Path("."))
tasks = job.tasks()
order = todo_order(tasks, [False] * len(tasks), predicted_seconds(tasks))
warm_up()
gc.collect()
tracemalloc.start()
out = []
for i in order:
    t = tasks[i]
    before = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    sim = Simulation(t.params, t.seed)
    sim.advance()
    sim.result()
    peak = tracemalloc.get_traced_memory()[1]
    del sim
    gc.collect()
    out.append({"L": t.params.L, "stop": t.params.stop, "before": before, "peak": peak})
print(json.dumps(out))
"""


def test_job_peak_bounds_a_real_worker_in_the_campaigns_order():
    """The campaign's order is not largest first: a full curve at 2D L = 128 (R = 0.4, gamma_max 2) is
    predicted longer than a dn_final-stopped sample at L = 256 (R = 0.1; the paper-2d jobs' high wing and
    low wing: predicted 0.17 s against 0.036 s), so a worker runs L = 128 first and L = 256 with L = 128's
    kernel, table and FFT plan still cached. Measured in a real run of that order: what stays allocated
    between the tasks is at most L = 128's declared cached bytes and at least 95 % of them (measured
    796,292 of 808,960), the job peak covers L = 256's peak plus it (largest first, the old assumption,
    gave L = 256's peak alone), and every measured task peak (above the interpreter's) is below the job
    peak."""
    text = """
name: order
seed: 1
gamma_max: 2.0
stop: dn_final
ensembles:
  - {dim: 2, L: 128, R: [0.4], samples: 1, stop: gamma_max}
  - {dim: 2, L: 256, R: [0.1], samples: 1}
"""
    job = parse_job(text, REPO)
    r = subprocess.run([sys.executable, "-c", _ORDER_PROBE], input=text, cwd=REPO, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = json.loads(r.stdout.strip().splitlines()[-1])
    assert [(x["L"], x["stop"]) for x in runs] == [(128, "gamma_max"), (256, "dn_final")]
    sizes = {p.L: p for p in (t.params for t in job.tasks())}
    est = {L: memory.estimate_task(p) for L, p in sizes.items()}
    small_cached = sum(est[128].cached.values())
    residue = runs[1]["before"] - runs[0]["before"]  # L = 128's caches, alive while L = 256 runs
    assert 0.95 * small_cached <= residue <= small_cached, (residue, est[128].cached)
    peak, where = memory.job_peak_bytes(list(sizes.values()))
    assert peak >= est[256].peak + residue, (peak, est[256].peak, residue)
    assert (peak, where) == (est[256].peak + memory.carry_bytes([est[128]]), (2, 256))
    assert all(x["peak"] <= peak for x in runs), (runs, peak)


def test_result_file_size_matches_a_real_file(tmp_path):
    """The planner's result-file size against the file the store creates (rows allocated at creation),
    within 10 %."""
    text = """
name: size
seed: 1
gamma_max: 1.0
dgamma: 0.01
output: out.h5
ensembles:
  - dim: 2
    L: [8, 16]
    R: {start: 0.1, stop: 0.9, step: 0.1}
    samples: 150
"""
    job = parse_job(text, tmp_path)
    info = st.JobInfo(job.name, job.text, job.model_hash(), job.variant, job.seed)
    st.open_store(tmp_path / "out.h5", info, job.tasks(), None).close()
    real = (tmp_path / "out.h5").stat().st_size
    from hpcepm.campaign.preflight import file_bytes

    pred = file_bytes(job, {(2, 8): 1350, (2, 16): 1350})  # the planner's (layout.file_bytes)
    assert abs(pred / real - 1) < 0.10, (pred, real)


# ------------------------------------------------------------------------------------------- slurm


def test_parse_slurm_shapes():
    s = parse_slurm("ntasks=129,cpus-per-task=1,time=24:00:00")
    assert (s.ntasks, s.cpus_per_task, s.time_s, s.nodes, s.workers) == (129, 1, 86400, 1, 128)
    assert s.busy_cores() == 128
    s = parse_slurm("ntasks=257, cpus-per-task=2, time=1-12:00:00, nodes=2, mem=256G")
    assert (s.time_s, s.nodes, s.ranks_per_node, s.mem) == (129600, 2, 129, 256 * 2**30)
    assert s.busy_cores() == 129 * 2
    assert (
        parse_time("90") == 5400 and parse_time("10:30") == 630 and parse_time("2-3") == 2 * 86400 + 3 * 3600
    )
    assert parse_mem("500000M") == 500000 * 2**20 and parse_mem("1T") == 2**40


@pytest.mark.parametrize(
    "text,msg",
    [
        ("ntasks=4,time=1:00:00", "cpus-per-task= is required"),
        ("ntasks=4,cpus-per-task=1,time=1:00:00,gpus=2", "unknown key 'gpus'"),
        ("ntasks=0,cpus-per-task=1,time=1:00:00", "ntasks='0'"),
        ("ntasks=4,cpus-per-task=1,time=soon", "time='soon'"),
        ("ntasks=4,cpus-per-task=1,time=00:05:00", "must exceed 360 s"),
        ("ntasks=4,cpus-per-task=1,time=1:00:00,nodes=5", "nodes=5 is more than ntasks=4"),
        ("ntasks=4 cpus-per-task=1", "not key=value"),
    ],
)
def test_parse_slurm_refuses(text, msg):
    with pytest.raises(PlanError, match=msg):
        parse_slurm(text)


def test_makespan_is_largest_first_list_scheduling():
    assert makespan(np.array([3.0, 3, 2, 2, 2]), 2) == 7.0  # LPT: 3+2+2 | 3+2
    assert makespan(np.array([5.0, 1, 1]), 8) == 5.0
    d = np.random.default_rng(0).uniform(1, 10, 1000)
    assert d.sum() / 16 <= makespan(d, 16) <= d.sum() / 16 + d.max()


def test_shard_max_follows_tasks_shard():
    """The planner's shard totals are those of hpcepm.job.tasks.shard on tasks of these costs."""
    from hpcepm.job.tasks import shard

    job = load_job(REPO / "jobs" / "2d.yaml")
    tasks = job.tasks()
    d = np.array([t.cost for t in tasks])
    n = 7
    real = max(sum(t.cost for t in shard(tasks, i, n)) for i in range(n))
    assert math.isclose(shard_max(d, n), real, rel_tol=1e-12)
    run = real * 1.0001
    k = array_size(d, run)
    assert shard_max(d, k) <= run and (k == 1 or shard_max(d, k - 1) > run or k > n)
    assert array_size(np.array([10.0, 1.0]), 5.0) is None


# ------------------------------------------------------------------------------------------- cost model


def _synthetic_points(dim=2, Ls=(32, 64, 128, 256), xs=(0.2, 0.4, 0.6), gamma=2.0):
    """Counts from planted power laws (sparse events and all)."""
    pts = []
    for L in Ls:
        N = L**dim
        for x in xs:
            c = {
                "triggers": 3.0 * N**0.7 * (1 + x),
                "sparse_steps": 2.0 * N**0.75,
                "events": 2.3 * N,
                "fft_steps": 0.03 * N**1.02,
                "sparse_events": 1.2 * N**0.95,
            }
            pts.append(Point("standard", dim, L, x, gamma, 1, 4, c, 0.0, 0.0, "engine"))
    return pts


def _units_table(Ls, dim=2):
    # per-site costs with a cache cliff between 256 and 1024: the model must follow it, not N^2
    a = [1e-9 * (L**dim) * (1.0 if L <= 256 else 3.0) for L in Ls]
    return {
        "1": {
            str(dim): {
                "L": list(Ls),
                "trigger": a,
                "sparse1": a,
                "site": [0.4 * v for v in a],
                "fft": [5 * v * math.log2(L**dim) for v, L in zip(a, Ls, strict=True)],
            }
        }
    }


def test_cost_model_recovers_a_planted_model():
    """Fit on L <= 256 of a planted model (3 % noise), predict L = 1024: counts extrapolated, unit times
    at that L (beyond a planted cache cliff), lam recovered."""
    from hpcepm.plan.machinefit import m_pred

    Ls = (32, 64, 128, 256, 1024)
    units = _units_table(Ls)
    truth = MachineFit(lam=1.4, tau_T=2e-5)
    probe = CostModel(units, {"procs": 1}, [], {}, {}, {}, {})
    rng = np.random.default_rng(2)
    pts = _synthetic_points()
    for p in pts:
        p.t = m_pred(truth, p.counts, probe.unit_times(2, p.L)[0]) * (1 + 0.03 * rng.standard_normal())
        p.t_sd = 0.1 * p.t
    fitted = build(pts, units, {"procs": 1}, {})
    m = fitted.machine["2"]
    # lam and tau_T come from the largest L alone (3 points): lam is well determined, tau_T (a few % of t) not
    assert abs(m.lam / 1.4 - 1) < 0.05 and m.n_points == 3
    target = _synthetic_points(Ls=(1024,), xs=(0.4,))[0]
    true_t = m_pred(truth, target.counts, fitted.unit_times(2, 1024)[0])
    pr = fitted.predict(2, 1024, 0.4, 2.0)
    assert abs(pr.seconds / true_t - 1) < 0.08
    assert 0 < pr.rel_sigma < 0.3
    for c in COUNTS:
        assert abs(pr.counts[c] / target.counts[c] - 1) < 0.03
    assert math.isclose(sum(pr.shares.values()), 1.0)


def test_count_fit_extrapolation_term_is_measured():
    """k_extrap comes from predicting the largest L without it: a bent power law gets a larger term."""
    straight = _synthetic_points()
    bent = _synthetic_points()
    for p in bent:
        p.counts["fft_steps"] *= math.log(p.N) ** 2  # curvature in ln N
    k_straight = fit_count(straight, "fft_steps").k_extrap
    k_bent = fit_count(bent, "fft_steps").k_extrap
    assert k_bent > 3 * k_straight
    assert k_bent > 0.05


def test_result_file_points_get_sparse_events_from_the_calibration():
    """A result-file point has no sparse_events: the model's ratio sparse_events / events fills it in."""
    m = CostModel.load(PACKAGED)
    p = Point(
        "standard",
        2,
        256,
        0.3,
        2.0,
        1,
        10,
        {
            "triggers": 2500.0,
            "sparse_steps": 11000.0,
            "events": 150000.0,
            "fft_steps": 2000.0,
            "sparse_events": math.nan,
        },
        3.0,
        0.3,
        "x.h5",
    )
    c = m.counts_of(p)
    pc, _ = m.predict_counts("standard", 2, 256, 0.3, 2.0)
    assert math.isclose(c["sparse_events"] / 150000.0, pc["sparse_events"][0] / pc["events"][0])
    assert 0.2 < c["sparse_events"] / c["events"] < 0.9


def test_slowdown_rule():
    """s(D, L, busy) = 1 + (F - 1) min(1, (busy - 1) / (P - 1)), F interpolated in ln N."""
    m = CostModel({}, {"procs": 4, "2": {"L": [256, 1024], "factor": [1.0, 2.0]}}, [], {}, {}, {}, {})
    assert m.slowdown_factor(2, 1024, 1) == 1.0
    assert m.slowdown_factor(2, 1024, 4) == 2.0
    assert m.slowdown_factor(2, 1024, 128) == 2.0
    assert math.isclose(m.slowdown_factor(2, 1024, 2), 1 + 1 / 3)
    assert math.isclose(m.slowdown_factor(2, 512, 4), 1.5)
    assert m.slowdown_factor(3, 64, 4) == 1.0  # nothing measured in 3D: no slow-down


def test_packaged_calibration_loads_and_round_trips(tmp_path):
    m = CostModel.load(PACKAGED)
    m.save(tmp_path / "c.json")
    m2 = CostModel.load(tmp_path / "c.json")
    for dim, L, x in ((2, 512, 0.25), (2, 4096, 0.3), (3, 48, 0.32), (3, 164, 0.37)):
        a, b = m.predict(dim, L, x, 2.0), m2.predict(dim, L, x, 2.0)
        assert a.seconds == b.seconds and a.rel_sigma == b.rel_sigma
        assert a.seconds > 0 and 0 < a.rel_sigma < 2
    assert m.meta["baseline_rss"] > 50 * 2**20


def test_cost_grows_about_like_n_squared():
    """At the paper's sizes the packaged model's cost grows about like N^2 (local exponent 1.7 .. 2.6: the
    cache cliffs and the log N of the FFT steps on top)."""
    m = CostModel.load(PACKAGED)
    for dim, L1, L2 in ((2, 1024, 4096), (3, 64, 164)):
        t1, t2 = m.predict(dim, L1, 0.3, 2.0).seconds, m.predict(dim, L2, 0.3, 2.0).seconds
        slope = math.log(t2 / t1) / math.log((L2 / L1) ** dim)
        assert 1.7 < slope < 2.6, slope


# ------------------------------------------------------------------------------------------- CLI


def test_plan_cli_json_and_text(tmp_path, capsys):
    """--plan prints per-(D, L) rows whose sums are the totals, writes nothing, needs no MPI."""
    before = sorted(p.name for p in (REPO / "jobs").iterdir())
    rc = campaign_main(
        [
            str(REPO / "jobs" / "paper-3d.yaml"),
            "--plan",
            "--json",
            "--slurm",
            "ntasks=129,cpus-per-task=1,time=24:00:00",
        ]
    )
    assert rc == 0
    obj = json.loads(capsys.readouterr().out)
    job = load_job(REPO / "jobs" / "paper-3d.yaml")
    assert obj["tasks"] == job.n_tasks == sum(r["tasks"] for r in obj["rows"])
    assert math.isclose(obj["totals"]["core_hours"], sum(r["core_hours"] for r in obj["rows"]))
    assert [r["L"] for r in obj["rows"]] == [48, 64, 80, 104, 128, 164]
    assert obj["slurm"]["workers"] == 128 and obj["slurm"]["campaign"]["requeues"] >= 0
    assert sorted(p.name for p in (REPO / "jobs").iterdir()) == before
    assert not Path(job.output).exists() or Path(job.output).stat().st_size > 0
    rc = campaign_main([str(REPO / "jobs" / "paper-2d.yaml"), "--plan"])
    text = capsys.readouterr().out
    assert rc == 0 and "core-hours" in text and "4096" in text


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--plan"], "job file is required"),
        (["JOB", "--plan", "--slurm", "ntasks=2"], "cpus-per-task= is required"),
        (["JOB", "--plan", "--out", "x.yaml"], "--out belongs to --refine"),
        (["JOB", "--plan", "--calibrate", "missing.h5"], "no such file"),
        (["JOB", "--plan", "--refine", "a.h5"], "separate commands"),
        (["JOB", "--slurm", "ntasks=2,cpus-per-task=1,time=1:00:00"], "belong(s) to --plan or --refine"),
        (["JOB", "--json"], "belong(s) to --plan or --refine"),
    ],
)
def test_plan_cli_refuses(argv, msg, capsys, tmp_path):
    argv = [str(REPO / "jobs" / "smoke.yaml") if a == "JOB" else a for a in argv]
    assert campaign_main(argv) == 2
    assert msg in capsys.readouterr().err


def test_calibrate_from_a_real_result_file(tmp_path):
    """A real campaign's file: --calibrate adds its points (counts and cpu_s) and rescales lam, tau_T by
    one factor fitted to them, so that the machine model at the points' own counts is right on average in
    log, weighted by samples (machinefit.machine_factor): sum n ln(t / m_pred) = 0 over the two largest L.
    Not each L's own time: how L = 32 and 64 compare depends on the machine and its load (under
    two pytest workers 45 % off the packaged units' ratio), not on the code."""
    job = tmp_path / "job.yaml"
    job.write_text("""
name: cal
seed: 3
gamma_max: 1.0
dgamma: 0.01
output: cal.h5
ensembles:
  - dim: 2
    L: [32, 64]
    R: [0.2, 0.4]
    samples: 6
""")
    r = subprocess.run(
        [sys.executable, "-m", "hpcepm.cli.campaign", str(job)],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    pts = points_from_results(str(tmp_path / "cal.h5"))
    assert {(p.L, p.x, p.n) for p in pts} == {(32, 0.2, 6), (32, 0.4, 6), (64, 0.2, 6), (64, 0.4, 6)}
    assert all(p.gamma == 1.0 and p.t > 0 and p.counts["events"] > 0.5 * p.N for p in pts)
    from hpcepm.plan.calibrate import load_model

    model, src = load_model([str(tmp_path / "cal.h5")])
    assert "cal.h5" in src and "fitted to 4 result-file point(s)" in model.machine["2"].source
    from hpcepm.plan.machinefit import m_pred

    m = model.machine["2"]
    ln_r = np.array([np.log(p.t / m_pred(m, model.counts_of(p), model.unit_times(2, p.L, p.threads)[0]))
                     for p in pts])
    w = np.array([p.n for p in pts], dtype=float)
    assert abs(np.sum(w * ln_r) / np.sum(w)) < 1e-9, ln_r
    # the plan's prediction (from the fitted counts) of each point: one factor for all, within 3x each
    pred = np.array([model.predict(2, p.L, p.x, 1.0).seconds for p in pts])
    assert np.all(np.abs(np.log(np.array([p.t for p in pts]) / pred)) < np.log(3.0)), (pred, pts)


def test_profile_run_reads_the_engines_sparse_events():
    """profile_run's records carry the engine's counters, sparse_events among them (the events of the
    sparse steps, counted by the engine: tests/test_records.py): cumulative over the strains, at least
    the sparse steps and at most the events less those of the FFT steps, and those of a plain run of the
    same sample."""
    from hpcepm.plan.counts import COUNTS
    from hpcepm.plan.measure import CALIBRATION_SEED, profile_run

    prof = profile_run(2, 32, 0.3, 0, (0.25, 0.5))
    assert [r["gamma"] for r in prof] == [0.25, 0.5] and all(set(COUNTS) <= set(r) for r in prof)
    a, b = prof
    assert 0 < a["sparse_events"] <= b["sparse_events"] and a["events"] <= b["events"]
    p = SampleParams(dim=2, L=32, R=0.3, gamma_max=0.5, dgamma=0.01)
    k_star = Simulation(p, 0).fft_switch  # an FFT step has more than k_star sites, a sparse one >= 1
    assert b["sparse_steps"] <= b["sparse_events"] <= b["events"] - (k_star + 1) * b["fft_steps"]
    sim = Simulation(p, np.random.SeedSequence(CALIBRATION_SEED, spawn_key=(2, 32, int(round(0.3e9)), 0)))
    sim.advance()
    assert {c: b[c] for c in COUNTS} == {c: sim.rec.counters[c] for c in COUNTS}


@pytest.mark.slow
def test_calibrate_here_small(tmp_path):
    """--calibrate-here end to end on tiny shapes: the saved calibration loads and prices a job."""
    from hpcepm.plan.measure import calibrate_here

    model, path = calibrate_here(
        tmp_path / "cal.json",
        engine_shapes={2: (16, 32, 64), 3: (8, 12, 16)},
        xs=(0.2, 0.4, 0.6),
        samples=2,
        unit_shapes={2: (16, 32, 64), 3: (8, 12, 16)},
        slowdown_shapes={2: (64,)},
        precision_shapes={2: (32, 64)},
        log=None,
    )
    m = CostModel.load(path)
    # the packaged count points are adopted (their counts are any machine's), and said so
    from hpcepm.plan.machinefit import COUNTS_ONLY
    from hpcepm.plan.measure import packaged_count_points

    adopted = [p.to_json() for p in m.points if p.source == COUNTS_ONLY]
    assert adopted and adopted == [p.to_json() for p in packaged_count_points()[0]]
    assert "adopted_from" in m.meta["counts_measured"]
    # the checks below are of this run's own tiny shapes: without the adopted 2D L >= 512
    m = build([p for p in m.points if p.source != COUNTS_ONLY], m.units, m.slowdown, m.meta,
              precision=m.precision)
    tab = m.precision["float32"]["2"]  # the float32 speed ratio is measured and saved
    assert tab["L"] == [32, 64] and all(0.2 < f < 3 for f in tab["factor"]) and len(tab["rel_se"]) == 2
    assert m.meta["baseline_rss"] > 50 * 2**20 and m.slowdown["procs"] >= 1
    pr = m.predict(2, 64, 0.4, 2.0)
    meas = np.mean([p.t for p in m.points if p.L == 64 and p.dim == 2 and p.gamma == 2.0
                    and p.stop == "gamma_max"])
    assert abs(pr.seconds / meas - 1) < 0.5
    # the stopped runs are calibrated too, and priced from their own points
    stopped = [p for p in m.points if p.L == 64 and p.dim == 2 and p.stop == "dn_final"]
    assert len(stopped) == 3 and "2/dn_final" in m.machine
    ps = m.predict(2, 64, 0.2, 2.0, stop="dn_final")
    meas_s = np.mean([p.t for p in stopped if p.x == 0.2])
    assert ps.seconds < pr.seconds and abs(ps.seconds / meas_s - 1) < 1.0


@pytest.mark.parametrize("dim", [2, 3])
def test_pilot_jobs_feed_the_paper_jobs(dim):
    """Same model hash and result file as the paper job (its rows are the paper job's first samples where
    the R values coincide), every L up to the one whose samples take minutes, the stated task count."""
    import re

    paper = load_job(REPO / "jobs" / f"paper-{dim}d.yaml")
    pilot = load_job(REPO / "jobs" / f"paper-{dim}d-pilot.yaml")
    assert pilot.model_hash() == paper.model_hash() and pilot.output == paper.output
    claims = [
        int(m) for m in re.findall(r"= (\d+) tasks", (REPO / "jobs" / f"paper-{dim}d-pilot.yaml").read_text())
    ]
    assert claims == [pilot.n_tasks]
    paper_keys = {t.key_str for t in paper.tasks()}
    paper_L = {t.params.L for t in paper.tasks()}
    shared = [t for t in pilot.tasks() if t.params.L in paper_L]
    assert shared and all(t.key_str in paper_keys for t in shared)
    m = CostModel.load(PACKAGED)
    top = max(t.params.L for t in pilot.tasks())
    assert 30 < m.predict(dim, top, 0.3, 2.0).seconds < 3600  # the largest pilot samples: ~a minute or more


@pytest.mark.parametrize("dim,L", [(2, 32), (3, 8)])
def test_unit_timer_runs_the_engines_sparse_kernel(dim, L):
    """The calibration's sparse-step timer (plan.units.Bench.sparse, a numba loop) is the engine's kernel
    with Propagator.sparse_context(): bitwise the state of the same steps through the public apply_sparse,
    and the same count of unstable sites. (Its former copy of the argument list drifted from the kernel,
    a broad except hid the error, and the timer silently fell back to one Python call per step.)"""
    from hpcepm.plan.units import POOL, Bench

    for k in (1, 8):
        b = Bench(dim, L)
        b.th[b.pool[:3].ravel()] = 1e-3  # these sites become unstable: the scan must count them
        s0, th = b.s.copy(), b.th
        nu = b.sparse(k, reps=3)
        ref, unstable, nu_ref = s0.copy(), np.zeros_like(b.unstable), 0
        for r in range(3):
            nu_ref += b.prop.apply_sparse(ref, b.pool[r % POOL], b.d, k, th, 0.0, unstable)
        assert np.array_equal(b.s, ref)
        assert nu == nu_ref > 0


def test_precision_factor_prices_float32(tmp_path):
    """t(float32) = p(D, L) t(float64), p linear in ln N between measured L and clamped outside, its
    relative error added in quadrature; without a table float64's time with a note. The planner prices and
    sizes a float32 job with it (memory: 4-byte fields)."""
    model, _ = load_model()
    model.precision = {"float32": {"2": {"L": [64, 256], "factor": [0.9, 0.6], "rel_se": [0.02, 0.05]}}}
    f64 = model.predict(2, 128, 0.3, 2.0)
    f32 = model.predict(2, 128, 0.3, 2.0, precision="float32")
    assert math.isclose(f32.seconds / f64.seconds, 0.75, rel_tol=1e-12)  # halfway in ln N
    assert math.isclose(f32.rel_sigma**2 - f64.rel_sigma**2, 0.035**2, rel_tol=1e-9)  # interpolated too
    assert math.isclose(model.predict(2, 512, 0.3, 2.0, precision="float32").seconds
                        / model.predict(2, 512, 0.3, 2.0).seconds, 0.6, rel_tol=1e-12)  # eager at both
    f32_3d = model.predict(3, 16, 0.3, 2.0, precision="float32")
    assert f32_3d.seconds == model.predict(3, 16, 0.3, 2.0).seconds
    assert any("no float32 timing" in n for n in f32_3d.notes)
    # the planner: same job in both precisions
    from hpcepm.plan.planner import plan_job

    text = ("name: p\nseed: 1\nprecision: {p}\noutput: p.h5\n"
            "ensembles:\n  - {{dim: 2, L: 128, R: 0.3, samples: 4}}\n")
    plans = {p: plan_job(parse_job(text.format(p=p), tmp_path), model, "test")
             for p in ("float64", "float32")}
    r64, r32 = plans["float64"].rows[0], plans["float32"].rows[0]
    assert math.isclose(r32.sec / r64.sec, 0.75, rel_tol=1e-9)
    assert r64.mem_worker - r32.mem_worker >= 4 * 2 * 128**2  # s and th in 4 bytes instead of 8
    assert r64.ckpt_bytes - r32.ckpt_bytes == 4 * 2 * 128**2
