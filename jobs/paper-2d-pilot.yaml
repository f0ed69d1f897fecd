# Pilot of jobs/paper-2d.yaml: a few samples at every size up to the one whose samples run in minutes,
# to measure (1) what a sample costs on your machines (`--plan --calibrate` on its result) and (2) where
# the chi_dis peak is at these sizes (`--refine` on its result). Same model part (seed, variant,
# gamma_max, dgamma, precision) and same output file as the paper job: its rows are the first samples of
# the paper job's tasks wherever the R values coincide, and the smaller L (64, 128) anchor the fits
# across L. The sequence is in README.md, "Planning a campaign".
#   L = 64, 128: R 0.06 .. 0.46 step 0.04 (11 values), 200 / 100 samples
#   L = 256, 512: 11 values of the paper job's own grid, 100 / 30 samples
#   L = 1024: 3 values around the expected peak, 4 samples (timings, a first look)
#   2200 + 1100 + 1100 + 330 + 12 = 4742 tasks
# Predicted cost (`--plan --slurm ntasks=33,cpus-per-task=1,time=12:00:00`, packaged calibration):
#   0.79 core-hours (0.51 .. 1.31, 2 sigma), 89 s on 32 workers. Measured (`mpirun -n 2`, one worker, on
#   the 2-core AMD EPYC machine of the calibration, the other core busy with a calibration run): 0.72
#   core-hours of CPU in 44 min; per sample L = 256 / 512 / 1024 0.52 / 5.6 / 7.6 s against 0.50 / 6.4 /
#   11 s predicted (the stopped samples near R_c of L = 1024 are priced high: docs/PLANNING.md, "Counts")
name: paper-2d
variant: standard
seed: 2204106832
gamma_max: 2.0
dgamma: 0.01
stop: dn_final          # each value keeps the paper job's rule: full curves where it has its high wing
threads: 1
output: ../results/paper-2d.h5   # the paper job's file
ensembles:
  - {dim: 2, L: [64, 128], R: {start: 0.06, stop: 0.26, step: 0.04}, samples: {64: 200, 128: 100}}
  - {dim: 2, L: [64, 128], R: {start: 0.3, stop: 0.46, step: 0.04}, samples: {64: 200, 128: 100}, stop: gamma_max}
  - {dim: 2, L: 256, R: [0.09, 0.13, 0.17, 0.2, 0.22, 0.24, 0.26], samples: 100}
  - {dim: 2, L: 256, R: [0.3, 0.34, 0.38, 0.42], samples: 100, stop: gamma_max}
  - {dim: 2, L: 512, R: [0.11, 0.15, 0.19, 0.22, 0.24, 0.26, 0.28], samples: 30}
  - {dim: 2, L: 512, R: [0.32, 0.36, 0.4, 0.44], samples: 30, stop: gamma_max}
  - {dim: 2, L: 1024, R: [0.23, 0.26, 0.3], samples: 4}
