# Pilot of jobs/paper-3d.yaml: a few samples at every size up to the one whose samples run in minutes,
# to measure (1) what a sample costs on your machines (`--plan --calibrate` on its result) and (2) where
# the chi_dis peak is at these sizes (`--refine` on its result). Same model part (seed, variant,
# gamma_max, dgamma, precision) and same output file as the paper job: its rows are the first samples of
# the paper job's tasks wherever the R values coincide, and the smaller L (16, 24, 32) anchor the fits
# across L. The sequence is in README.md, "Planning a campaign".
#   L = 16, 24, 32: R 0.18 .. 0.50 step 0.04 (9 values), 200 / 100 / 60 samples
#   L = 48, 64: 10 values of the paper job's own grid, 60 / 20 samples
#   L = 80: 3 values around the expected peak, 4 samples (timings, a first look)
#   1800 + 900 + 540 + 600 + 200 + 12 = 4052 tasks
# Predicted cost (`--plan --slurm ntasks=33,cpus-per-task=1,time=12:00:00`, packaged calibration):
#   3.7 core-hours (2.0 .. 7.1, 2 sigma), 7 min on 32 workers; 9.3 core-hours with every sample run to
#   gamma_max
name: paper-3d
variant: standard
seed: 2204106833
gamma_max: 2.0
dgamma: 0.01
stop: dn_final          # each value keeps the paper job's rule: full curves where it has its high wing
threads: 1
output: ../results/paper-3d.h5   # the paper job's file
ensembles:
  - {dim: 3, L: [16, 24, 32], R: {start: 0.18, stop: 0.34, step: 0.04}, samples: {16: 200, 24: 100, 32: 60}}
  - {dim: 3, L: [16, 24, 32], R: {start: 0.38, stop: 0.5, step: 0.04}, samples: {16: 200, 24: 100, 32: 60},
     stop: gamma_max}
  - {dim: 3, L: 48, R: [0.17, 0.21, 0.25, 0.28, 0.3, 0.32, 0.34], samples: 60}
  - {dim: 3, L: 48, R: [0.37, 0.41, 0.45], samples: 60, stop: gamma_max}
  - {dim: 3, L: 64, R: [0.19, 0.23, 0.27, 0.3, 0.32, 0.34, 0.36], samples: 20}
  - {dim: 3, L: 64, R: [0.39, 0.43, 0.47], samples: 20, stop: gamma_max}
  - {dim: 3, L: 80, R: [0.3, 0.33, 0.36], samples: 4}
