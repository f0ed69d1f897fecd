"""The dn_final stop rule in real campaigns: the same seeds with and without it (README, "Stop rules").

    python -m benchmarks.stop_campaign [--samples-scale 1.0] [--np 3] [--json out.json]

For each lattice set below, two job files that differ only in `stop` (gamma_max / dn_final), hence with the
same task seeds, are run by `mpirun -n NP hpcepm-campaign` (NP - 1 workers; one plain process when mpirun is
missing). Printed per set and per R window (R_c +- 0.05, and the whole window): tasks, Delta n_max and its
strain identical in how many tasks (must be all), the mean CPU seconds per sample (the rows' cpu_s) with
and without the rule, their ratio, and the planner's prediction for the stop job against what it measured:
the packaged calibration with the full job's file given as the pilot (`--calibrate`: it fits this
machine's speed), `busy` = the workers sharing this machine.

Windows: 2D: the paper-2d job's L = 256 R values (0.09 .. 0.44, core 0.19 .. 0.26) at L = 128 and 256;
3D: R = 0.2 .. 0.45 at L = 24 and 32. R_c: this engine's chi_dis(Delta n_max) peaks (2D L = 256: 0.23,
L = 128: 0.20; 3D L = 24, 32: 0.30).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PAPER_2D_256 = (
    [round(0.09 + 0.02 * k, 2) for k in range(5)]
    + [round(0.19 + 0.01 * k, 2) for k in range(8)]
    + [round(0.28 + 0.02 * k, 2) for k in range(9)]
)
SETS = (
    # name, dim, L, R values, samples, R_c of this engine at that L
    ("2D L=128", 2, 128, PAPER_2D_256, 24, 0.20),
    ("2D L=256", 2, 256, PAPER_2D_256, 6, 0.23),
    ("3D L=24", 3, 24, [round(0.2 + 0.025 * k, 3) for k in range(11)], 24, 0.30),
    ("3D L=32", 3, 32, [round(0.2 + 0.025 * k, 3) for k in range(11)], 8, 0.30),
)
SEED = 4096_16
JOB = """name: {name}
variant: standard
seed: {seed}
gamma_max: 2.0
dgamma: 0.01
threads: 1
stop: {stop}
output: {output}
ensembles:
  - dim: {dim}
    L: {L}
    R: [{R}]
    samples: {samples}
"""


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e.update(
        {
            "OMPI_ALLOW_RUN_AS_ROOT": "1",
            "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
            "OMPI_MCA_rmaps_base_oversubscribe": "1",
        }
    )
    e["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [e.get("PYTHONPATH")])])
    return e


def run_job(path: Path, np_: int) -> None:
    cmd = [sys.executable, "-m", "hpcepm.cli.campaign", str(path)]
    if np_ > 1 and shutil.which("mpirun"):
        cmd = ["mpirun", "-n", str(np_), "--bind-to", "none", *cmd]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, cwd=REPO)
    if r.returncode != 0:
        raise SystemExit(f"{path}: exit {r.returncode}\n{r.stderr[-3000:]}")


def rows(path: Path) -> dict[str, dict[str, float]]:
    import h5py

    from hpcepm.results import schema

    with h5py.File(path, "r") as f:
        keys = schema.file_keys(f)
        cols = {k: f[f"obs/{k}"][...] for k in ("dn_max", "gamma_at_dn_max", "gamma_stop")}
        cols["cpu_s"] = f["tasks/cpu_s"][...]
        cols["R"] = f["tasks/R"][...]
        assert (f["tasks/status"][...] == schema.DONE).all(), path
    return {k: {c: v[i] for c, v in cols.items()} for i, k in enumerate(keys)}


def predicted_s(model, dim: int, L: int, R: float, stop: str, busy: int) -> float:
    return model.predict(dim, L, R, 2.0, 1, busy, "standard", stop).seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples-scale", type=float, default=1.0, help="scale every set's samples per R")
    ap.add_argument("--np", type=int, default=3, help="mpirun ranks (1 master + NP-1 workers)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--sets", default=None, help="comma-separated set names to run (default all)")
    a = ap.parse_args(argv)
    busy = max(1, a.np - 1)
    out = []
    head = (
        f"{'set':<9} {'window':<12} {'tasks':>5} {'identical':>9} {'full s':>8} {'stop s':>8} {'ratio':>6} "
        f"{'pred s':>8} {'pred/meas':>9} {'<g_stop>':>8}"
    )
    print(head, flush=True)
    with tempfile.TemporaryDirectory(prefix="hpcepm-stop-bench-") as tmp:
        for name, dim, L, Rs, samples, rc in SETS:
            if a.sets and name not in a.sets.split(","):
                continue
            n = max(2, int(round(samples * a.samples_scale)))
            files = {}
            for stop in ("gamma_max", "dn_final"):
                d = Path(tmp) / f"{dim}_{L}_{stop}"
                d.mkdir()
                job = d / "job.yaml"
                job.write_text(
                    JOB.format(
                        name=f"bench-{dim}-{L}",
                        seed=SEED,
                        stop=stop,
                        output="out.h5",
                        dim=dim,
                        L=L,
                        R=", ".join(repr(r) for r in Rs),
                        samples=n,
                    )
                )
                run_job(job, a.np)
                files[stop] = rows(d / "out.h5")
            full, stopped = files["gamma_max"], files["dn_final"]
            def identical(k: str, full=full, stopped=stopped) -> bool:
                cols = ("dn_max", "gamma_at_dn_max")
                return all(full[k][c].tobytes() == stopped[k][c].tobytes() for c in cols)

            same = sum(identical(k) for k in full)
            # the planner as a user runs it: the full job's file as the pilot (--calibrate), which fits
            # this machine's speed, then the stop job's cost from the calibrated stopped-run counts
            from hpcepm.plan.calibrate import load_model

            model, _ = load_model([str(Path(tmp) / f"{dim}_{L}_gamma_max" / "out.h5")])
            pred = {R: predicted_s(model, dim, L, R, "dn_final", busy) for R in Rs}
            for window, sel in (
                ("R_c+-0.05", lambda R, rc=rc: abs(R - rc) <= 0.05 + 1e-9),
                ("whole", lambda R: True),
            ):
                keys = [k for k in full if sel(float(full[k]["R"]))]
                tf = float(np.mean([full[k]["cpu_s"] for k in keys]))
                ts = float(np.mean([stopped[k]["cpu_s"] for k in keys]))
                ps = float(np.mean([pred[float(full[k]["R"])] for k in keys]))
                gs = float(np.mean([stopped[k]["gamma_stop"] for k in keys]))
                ident = sum(identical(k) for k in keys)
                row = {
                    "set": name,
                    "window": window,
                    "tasks": len(keys),
                    "identical": ident,
                    "full_s": tf,
                    "stop_s": ts,
                    "ratio": tf / ts,
                    "pred_s": ps,
                    "pred_over_meas": ps / ts,
                    "gamma_stop": gs,
                }
                out.append(row)
                print(
                    f"{name:<9} {window:<12} {len(keys):>5} {ident:>9} {tf:>8.3f} {ts:>8.3f} {tf / ts:>6.2f} "
                    f"{ps:>8.3f} {ps / ts:>9.2f} {gs:>8.3f}",
                    flush=True,
                )
            if same != len(full):
                print(
                    f"ERROR: {name}: Delta n_max or its strain differ in {len(full) - same} task(s)",
                    flush=True,
                )
                return 1
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
