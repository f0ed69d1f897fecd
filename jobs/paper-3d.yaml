# The 3D campaign of Rossi, Biroli, Ozawa, Tarjus, Zamponi (arXiv:2204.10683), for a cluster.
# Sizes L = 48, 64, 80, 104, 128, 164 with the paper's sample counts (800-2000 / 800-1000 / 800-1000 /
# 400-1000 / 200-500 / 100-200): the upper count in a dense core around the chi_dis peak, the lower one
# on the low wing; the high wing gets the samples R_o needs (below).
# Windows: the paper's peak positions (its fit R_c(N) = 0.5 - 1.29 N^-0.15 and its exponents are declared
# once in hpcepm/analysis/paper.py, which hpcepm-analyze sets beside the measured values) run from
# R_c = 0.27 (L = 48) to 0.37 (L = 164) (here interpolated linearly in ln L: 0.27 / 0.293 / 0.312 / 0.333 /
# 0.350 / 0.370); this engine measures the peak of
# 3D L = 48 higher, near 0.32 (40 samples per R: chi_dis 1564 / 2717 / 1155 at R = 0.28 / 0.32 / 0.36).
# Per L, so that both are inside:
#   core       R_c - 0.02 ... R_c + 0.08, step 0.01 (11 values)
#   wings      0.10 on each side of the core, step 0.02 (10 values: the FWHM and the collapse)
# 6 L x 21 values, with the samples here = 86450 tasks.
# Stop rules (README, "Stop rules"): the core and low wing end each sample once Delta n_max is final
# (stop: dn_final, exact); the high wing, which serves R_o and the stress-strain curves, keeps full
# curves (stop: gamma_max).
# High-wing samples (README, "High-wing sample counts"): the per-sample scatter of the overshoot falls as
# L^-1.24 at the least (python -m benchmarks.overshoot_samples); n(L) = 800 (L/48)^-2.48,
# to the nearest 10 and at least 40, gives every L the standard error of L = 48 with 800:
# 800 / 390 / 230 / 120 / 70 / 40.
# Predicted cost (`hpcepm-campaign jobs/paper-3d.yaml --plan --slurm ntasks=129,cpus-per-task=1,
# time=24:00:00`, packaged calibration: one AMD EPYC machine, 2026-12-24; 2-sigma ranges, which a pilot's
# `--calibrate` narrows; the lazy engine path (every L here) priced by the calibration's measured lazy /
# eager ratios: docs/PLANNING.md, "Engine path"):
#   L = 48: 1.2 s per sample, 9.7 core-hours     L = 64: 3.9 s, 18      L = 80: 11 s, 48
#   L = 104: 43 s, 160                           L = 128: 2.9 min, 333  L = 164: 21 min, 1.0e3 (2.4e2 .. 4.6e3)
#   total 1.6e3 core-hours (4.9e2 .. 5.9e3); one 128-core node: 12 h of computing, no requeue;
#   1.04 GiB per worker, result file 296 MiB, 24 GiB of checkpoints. On the eager path (the same
#   calibration without its lazy / eager ratios): 6.0e3, 47 h.
#   With the paper's lower counts on the high wings (800 / 800 / 400 / 200 / 100 at L = 64 .. 164): 2.4e3
#   (eager 8.9e3). The calibration before (its unit times from an Intel Xeon) said 2.9e3 (4.1e3 with the
#   paper's counts), 1.25e4 on the eager path; before the stop rules, every sample run to gamma_max, 6.2e4.
# Error forecast (`hpcepm-campaign jobs/paper-3d.yaml --plan`: packaged measurements at 3D L = 8 / 16,
# hpcepm/plan/forecast.json, extrapolated in L by the rules it prints; README, "The error forecast"),
# L = 48 / 64 / 80 / 104 / 128 / 164:
#   R_c(L) +- 0.0028 / 0.0038 / 0.0037 / 0.0036 / 0.0048 / 0.0072; peak height 2 / 3 / 3 / 3 / 5 / 7 %;
#   both half-maximum crossings inside the R values at every L (chi_dis there 3 ... 13 %);
#   R_o(L) not measurable at any L: at L = 16 O exceeds 3 SE up to R = 0.9 and stays positive up to 1.3
#   (its zero ~1.32 from O's descent; 1.25 at L = 8), above the high windows' ends (0.45 ... 0.55); the
#   forecast's fix: full curves up to R = 1.36 (unless R_o(L) falls steeply beyond L = 16).
# Before submitting: run jobs/paper-3d-pilot.yaml, then --plan --calibrate and --refine on its result
# (README, "Planning a campaign"). Seeds are keyed by the R value: R values or samples added later (by
# --refine) extend the same result file, and the pilot's rows are the first samples of these tasks.
name: paper-3d
variant: standard
seed: 2204106833
gamma_max: 2.0          # past the yield (gamma ~ 0.5-1.1) into the steady state; cannot be raised later
dgamma: 0.01            # 201 grid strains (Delta n_max, Delta sigma_max are exact, not on the grid)
stop: dn_final          # core and low wing: end each sample once Delta n_max is final (README, "Stop rules")
threads: 1              # cores per worker, not part of the model (see jobs/paper-2d.yaml)
output: ../results/paper-3d.h5   # relative to this file's directory: <repo>/results/paper-3d.h5
ensembles:
  # L = 48: paper R_c ~ 0.270 (this engine: 0.32)
  - {dim: 3, L: 48, R: {start: 0.25, stop: 0.35, step: 0.01}, samples: 2000}   # core
  - {dim: 3, L: 48, R: {start: 0.15, stop: 0.23, step: 0.02}, samples: 800}   # low wing
  - {dim: 3, L: 48, R: {start: 0.37, stop: 0.45, step: 0.02}, samples: 800, stop: gamma_max}   # high wing, R_o: full curves
  # L = 64: paper R_c ~ 0.293
  - {dim: 3, L: 64, R: {start: 0.27, stop: 0.37, step: 0.01}, samples: 1000}   # core
  - {dim: 3, L: 64, R: {start: 0.17, stop: 0.25, step: 0.02}, samples: 800}   # low wing
  - {dim: 3, L: 64, R: {start: 0.39, stop: 0.47, step: 0.02}, samples: 390, stop: gamma_max}   # high wing, R_o: full curves
  # L = 80: paper R_c ~ 0.312
  - {dim: 3, L: 80, R: {start: 0.29, stop: 0.39, step: 0.01}, samples: 1000}   # core
  - {dim: 3, L: 80, R: {start: 0.19, stop: 0.27, step: 0.02}, samples: 800}   # low wing
  - {dim: 3, L: 80, R: {start: 0.41, stop: 0.49, step: 0.02}, samples: 230, stop: gamma_max}   # high wing, R_o: full curves
  # L = 104: paper R_c ~ 0.333
  - {dim: 3, L: 104, R: {start: 0.31, stop: 0.41, step: 0.01}, samples: 1000}   # core
  - {dim: 3, L: 104, R: {start: 0.21, stop: 0.29, step: 0.02}, samples: 400}   # low wing
  - {dim: 3, L: 104, R: {start: 0.43, stop: 0.51, step: 0.02}, samples: 120, stop: gamma_max}   # high wing, R_o: full curves
  # L = 128: paper R_c ~ 0.350
  - {dim: 3, L: 128, R: {start: 0.33, stop: 0.43, step: 0.01}, samples: 500}   # core
  - {dim: 3, L: 128, R: {start: 0.23, stop: 0.31, step: 0.02}, samples: 200}   # low wing
  - {dim: 3, L: 128, R: {start: 0.45, stop: 0.53, step: 0.02}, samples: 70, stop: gamma_max}   # high wing, R_o: full curves
  # L = 164: paper R_c ~ 0.370
  - {dim: 3, L: 164, R: {start: 0.35, stop: 0.45, step: 0.01}, samples: 200}   # core
  - {dim: 3, L: 164, R: {start: 0.25, stop: 0.33, step: 0.02}, samples: 100}   # low wing
  - {dim: 3, L: 164, R: {start: 0.47, stop: 0.55, step: 0.02}, samples: 40, stop: gamma_max}   # high wing, R_o: full curves
