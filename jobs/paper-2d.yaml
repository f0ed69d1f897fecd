# The 2D campaign of Rossi, Biroli, Ozawa, Tarjus, Zamponi (arXiv:2204.10683), for a cluster.
# Sizes L = 256 ... 4096 with the paper's sample counts (1000-2000 / 400-600 / 400-600 / 200-400 /
# 100-200): the upper count in a dense core around the chi_dis peak, the lower one on the low wing; the
# high wing gets the samples R_o needs (below).
# Windows: the paper's fit R_c(N) = 0.35 - 0.61 N^-0.14 (with its exponents and R_o, declared once in
# hpcepm/analysis/paper.py, which hpcepm-analyze sets beside the measured values) puts the peak at R_c = 0.221 / 0.244 / 0.262 /
# 0.278 / 0.291 (L = 256 ... 4096); a scan of L = 256 with this engine puts it at 0.23. Per L:
#   core       R_c - 0.03 ... R_c + 0.04, step 0.01 (8 values: the peak, its height, the parabola fit)
#   wings      0.10 below the core and up to ~0.44 above it, step 0.02 (the FWHM and the collapse need
#              chi_dis below half maximum on both sides; above: the overshoot onset R_o ~ 0.36)
# 5 L x 8 core + 61 wing values, with the samples here = 53640 tasks.
# Stop rules (README, "Stop rules"): the core and low wing end each sample once Delta n_max is final
# (stop: dn_final, exact); the high wing, which serves R_o and the stress-strain curves, keeps full
# curves (stop: gamma_max).
# High-wing samples (README, "High-wing sample counts"): R_o needs the mean stress-strain curve only, whose
# per-sample scatter falls as L^-0.84 (python -m benchmarks.overshoot_samples); n(L) = 1000 (L/256)^-1.66,
# to the nearest 10 and at least 40, gives every L the standard error of L = 256 with 1000:
# 1000 / 320 / 100 / 40 / 40.
# Predicted cost (`hpcepm-campaign jobs/paper-2d.yaml --plan --slurm ntasks=129,cpus-per-task=1,
# time=24:00:00`, packaged calibration: one AMD EPYC machine, 2026-12-24; 2-sigma ranges, which a pilot's
# `--calibrate` narrows; the lazy engine path of L >= 1024 priced by the calibration's measured lazy /
# eager ratios: docs/PLANNING.md, "Engine path"):
#   L = 256: 0.43 s per sample, 3.6 core-hours   L = 512: 5.1 s, 13     L = 1024: 17 s, 34
#   L = 2048: 4.3 min, 3.2e2 (64 .. 1.6e3)       L = 4096: 110 min, 4.3e3 (4.8e2 .. 3.8e4)
#   total 4.6e3 core-hours (5.7e2 .. 4.0e4); one 128-core node: 36 h of computing, 1 requeue;
#   2.6 GiB per worker, result file 180 MiB, 66 GiB of checkpoints.
#   L = 4096: 19.7 min per core sample, 15.5 h per high-wing one (3.7e3 of the total: the 2D full runs
#   keep L = 1024's measured ratio 0.36). On the eager path (the same calibration without its lazy /
#   eager ratios): 2.0e4, 6.4 d.
#   With the paper's lower counts on the high wings (400 / 400 / 200 / 100 at L = 512 .. 4096): 1.11e4
#   (eager 3.7e4). The calibration before (its unit times from an Intel Xeon, counts extrapolated from
#   L <= 256) said 1.4e4 (3.2e4 with the paper's counts), 5.6e4 on the eager path; before the stop rules,
#   every sample run to gamma_max, 2.8e5.
# Error forecast (`hpcepm-campaign jobs/paper-2d.yaml --plan`: packaged measurements at 2D L = 32 / 64,
# hpcepm/plan/forecast.json, extrapolated in L by the rules it prints; README, "The error forecast"),
# L = 256 / 512 / 1024 / 2048 / 4096:
#   R_c(L) +- 0.0019 / 0.003 / 0.0025 / 0.0026 / 0.0031; peak height 2 / 4 / 4 / 5 / 7 %;
#   both half-maximum crossings inside the R values at every L (chi_dis there 4 ... 10 %);
#   R_o(L) +- 0.0018 / 0.0021 / 0.0025 / 0.0026 at L <= 2048; at L = 4096 not measurable: this engine's
#   R_o (0.345 at L = 32, 64; the paper's 0.36) lies below the high wing's first R = 0.35 and the stopped
#   core cannot be judged; the forecast's fix: full curves down to R = 0.324 (error 0.0017 with 40).
# Before submitting: run jobs/paper-2d-pilot.yaml, then --plan --calibrate and --refine on its result
# (README, "Planning a campaign"). Seeds are keyed by the R value: R values or samples added later (by
# --refine) extend the same result file, and the pilot's rows are the first samples of these tasks.
name: paper-2d
variant: standard
seed: 2204106832
gamma_max: 2.0          # past the yield (gamma ~ 0.5-1.1) into the steady state; cannot be raised later
dgamma: 0.01            # 201 grid strains (Delta n_max, Delta sigma_max are exact, not on the grid)
stop: dn_final          # core and low wing: end each sample once Delta n_max is final (README, "Stop rules")
threads: 1              # cores per worker, in every step; not part of the model (every count gives the
                        # same bits; HPCEPM_THREADS, set by the SLURM scripts from --cpus-per-task,
                        # overrides it). One thread per worker gets the most samples per core-hour (2D
                        # L = 1024 here: 2 workers x 1 thread 1.78x one worker alone, 1 worker x 2
                        # threads 1.52x); more threads shorten one sample (2D L = 2048: 2.1x with 2)
output: ../results/paper-2d.h5   # relative to this file's directory: <repo>/results/paper-2d.h5
ensembles:
  # L = 256: paper R_c = 0.221
  - {dim: 2, L: 256, R: {start: 0.19, stop: 0.26, step: 0.01}, samples: 2000}   # core
  - {dim: 2, L: 256, R: {start: 0.09, stop: 0.17, step: 0.02}, samples: 1000}   # low wing
  - {dim: 2, L: 256, R: {start: 0.28, stop: 0.44, step: 0.02}, samples: 1000, stop: gamma_max}   # high wing, R_o: full curves
  # L = 512: paper R_c = 0.244
  - {dim: 2, L: 512, R: {start: 0.21, stop: 0.28, step: 0.01}, samples: 600}   # core
  - {dim: 2, L: 512, R: {start: 0.11, stop: 0.19, step: 0.02}, samples: 400}   # low wing
  - {dim: 2, L: 512, R: {start: 0.3, stop: 0.44, step: 0.02}, samples: 320, stop: gamma_max}   # high wing, R_o: full curves
  # L = 1024: paper R_c = 0.262
  - {dim: 2, L: 1024, R: {start: 0.23, stop: 0.3, step: 0.01}, samples: 600}   # core
  - {dim: 2, L: 1024, R: {start: 0.13, stop: 0.21, step: 0.02}, samples: 400}   # low wing
  - {dim: 2, L: 1024, R: {start: 0.32, stop: 0.44, step: 0.02}, samples: 100, stop: gamma_max}   # high wing, R_o: full curves
  # L = 2048: paper R_c = 0.278
  - {dim: 2, L: 2048, R: {start: 0.24, stop: 0.31, step: 0.01}, samples: 400}   # core
  - {dim: 2, L: 2048, R: {start: 0.14, stop: 0.22, step: 0.02}, samples: 200}   # low wing
  - {dim: 2, L: 2048, R: {start: 0.33, stop: 0.43, step: 0.02}, samples: 40, stop: gamma_max}   # high wing, R_o: full curves
  # L = 4096: paper R_c = 0.291
  - {dim: 2, L: 4096, R: {start: 0.26, stop: 0.33, step: 0.01}, samples: 200}   # core
  - {dim: 2, L: 4096, R: {start: 0.16, stop: 0.24, step: 0.02}, samples: 100}   # low wing
  - {dim: 2, L: 4096, R: {start: 0.35, stop: 0.45, step: 0.02}, samples: 40, stop: gamma_max}   # high wing, R_o: full curves
